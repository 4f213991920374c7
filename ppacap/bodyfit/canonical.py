"""The whole-body model: every frame's coloured actor points carried onto the fitted body and
fused there, as one offset (along the posed vertex normal) and one colour per anny vertex.

Per frame, the fitted body is posed at the frame's time and each actor point's camera ray is cast
onto it: the point's distance along the ray to the hit (within ``max_match_m``), times the cosine
between ray and surface normal, is one sample of the offset of the hit triangle's corners (split
by barycentric weight). A sample weighs cos^2 (nothing below ``min_cos``: the silhouette's grazing
rim) over the frame's depth noise plus ``fit_error_m`` squared. Along the ray, depth noise stays
on the ray and averages out; matching each point to its nearest vertex instead biases the
offsets outwards (a noisy point behind a limb's surface lands on the limb's sides, where the
viewing test drops it; docs/reconstruction.md has the figures). Samples accumulate per vertex in
a histogram of offsets (``bin_m`` wide) with each bin's weighted offset and colour sums, so the
clouds stream through once; at the end each vertex's offset and colour are the weighted means
of the samples within ``trim_m`` of its weighted median (a few mixed pixels or a frame whose pose
fit is off move it little), the offset shrunk towards 0 by its precision against
``prior_offset_m``. The offsets are then smoothed over the seen vertices (``smoothing_iterations``
of a Laplacian); never-seen vertices keep offset 0 (the fitted body's surface) and take their
colour from seen neighbours up to ``fill_rings`` edges away (grey beyond).

Offsets lie along the posed vertex normal, so the same offsets dress the body in every pose
(``CanonicalModel.posed_vertices``) and in the standing rest pose (``rest_vertices``). What no
offset along the normal can express (a fitted limb that is off sideways) remains the fit's.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydantic import Field

from ppacap.bodyfit.fit import BodyFit, FittedPose
from ppacap.errors import PpacapError
from ppacap.pipeline.stage import Params
from ppacap.progress import ProgressCallback, report_progress
from ppacap.reconstruction.fusion import FrameCloud
from ppacap.sim.body import POSE_BATCH, BodyShape, body_model, vertex_normals
from ppacap.sim.gait import standing_pose

SMOOTHING_STEP = 0.5
"""Each smoothing iteration moves a seen vertex's offset this far towards its seen neighbours' mean."""
UNSEEN_GREY = 128
"""The colour of vertices too far from every seen one to borrow a colour."""
MESH_SUFFIXES = (".ply", ".glb")


class CanonicalParams(Params):
    """Parameters of the whole-body fusion: which points count where on the body, and how their samples combine."""

    max_match_m: float = Field(
        0.15, gt=0.0, le=1.0, description="A point farther than this along its camera ray from the posed body is not fused"
    )
    max_offset_m: float = Field(
        0.1, gt=0.0, le=0.3, description="Samples farther than this along the vertex normal are dropped (a few depth-noise sigmas)"
    )
    min_cos: float = Field(
        0.2, ge=0.0, lt=1.0, description="A surface seen at a cosine below this (its normal against the camera ray) takes no sample"
    )
    bin_m: float = Field(0.005, gt=0.0, le=0.05, description="Width of each vertex's histogram of offset samples")
    fit_error_m: float = Field(0.01, gt=0.0, le=0.3, description="The fitted pose's error per frame, added to each cloud's depth noise")
    prior_offset_m: float = Field(
        0.02,
        gt=0.0,
        le=0.3,
        description="The offsets expected (clothing, hair): a vertex's offset shrinks towards the fit by its samples' precision against this",
    )
    trim_m: float = Field(0.03, gt=0.0, le=0.3, description="Average the samples within this much of each vertex's weighted median")
    min_weight: float = Field(
        2.0, gt=0.0, description="A vertex with less viewing weight than this (cos^2 per sample) counts as never seen"
    )
    smoothing_iterations: int = Field(3, ge=0, le=100, description="Laplacian smoothing iterations of the offsets over the seen vertices")
    fill_rings: int = Field(4, ge=0, le=50, description="Never-seen vertices take the colour of seen ones up to this many edges away")


@dataclass
class CanonicalModel:
    """The fused whole-body model: the fitted shape plus a per-vertex offset and colour."""

    shape: BodyShape
    offsets_m: np.ndarray
    """(V,) per anny vertex, along the posed vertex normal (0 where never seen)."""
    colors: np.ndarray
    """(V, 3) uint8."""
    weights: np.ndarray
    """(V,) the viewing weight (sum of cos^2) each vertex gathered; 0 where never seen (below ``min_weight``)."""
    frames: int = 0
    """Clouds fused (those with a pose in the fit)."""
    skipped: int = 0
    """Clouds skipped: the fit has no pose at their time."""

    @property
    def triangles(self) -> np.ndarray:
        """anny's (F, 3) triangles."""
        return body_model(self.shape).triangles

    @property
    def seen(self) -> np.ndarray:
        """(V,) bool: the vertices that gathered at least the fusion's ``min_weight``."""
        return self.weights > 0

    def _dressed(self, actor_vertices: np.ndarray) -> np.ndarray:
        return actor_vertices + self.offsets_m[:, None] * vertex_normals(actor_vertices, self.triangles)

    def posed_vertices(self, poses: list[FittedPose]) -> list[np.ndarray]:
        """World-frame vertices (V, 3) at each pose: the fitted body posed, plus the offsets along its posed vertex normals."""
        if not poses:
            return []
        vertices, _ = body_model(self.shape).pose(np.stack([p.rotvecs for p in poses]))
        dressed = self._dressed(vertices)
        return [v @ p.world_from_actor[:3, :3].T + p.world_from_actor[:3, 3] for v, p in zip(dressed, poses, strict=True)]

    def rest_vertices(self) -> np.ndarray:
        """(V, 3) actor frame (x forward, y left, z up), the standing pose, offsets applied."""
        vertices, _ = body_model(self.shape).pose(standing_pose().rotvecs[None])
        return self._dressed(vertices)[0]


class _Samples:
    """Each vertex's histogram of offset samples (precision-weighted), with the bins' weighted offset and colour sums."""

    def __init__(self, vertex_count: int, params: CanonicalParams) -> None:
        self.params = params
        self.bins = max(1, math.ceil(2 * params.max_offset_m / params.bin_m))
        size = vertex_count * self.bins
        self.viewing = np.zeros(vertex_count)
        self.precision = np.zeros(size)
        self.offset = np.zeros(size)
        self.color = np.zeros((size, 3))

    def add(self, cloud: FrameCloud, vertices: np.ndarray, normals: np.ndarray, triangles: np.ndarray) -> None:
        """Cast each of one cloud's points' camera rays onto the posed body (world frame) and add its samples to the hit triangle's corners."""
        p = self.params
        if len(cloud.points_m) == 0:
            return
        eye = cloud.world_from_camera[:3, 3]
        ray = cloud.points_m - eye
        range_m = np.linalg.norm(ray, axis=1)
        direction = ray / np.maximum(range_m, 1e-9)[:, None]
        hit_m, triangle, barycentric = _cast(vertices, triangles, eye, direction)
        along = hit_m - range_m  # > 0: the point is nearer the camera than the body
        hit = np.isfinite(hit_m) & (np.abs(along) <= p.max_match_m)
        corners = triangles[triangle[hit]]
        weights = barycentric[hit]
        normal = np.einsum("nk,nkj->nj", weights, normals[corners])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        cos = -np.einsum("ij,ij->i", direction[hit], normal)
        offset = along[hit] * cos
        keep = (cos >= p.min_cos) & (np.abs(offset) < p.max_offset_m)
        corners, weights, offset, viewing = corners[keep], weights[keep], offset[keep], cos[keep] ** 2
        colors = cloud.colors[hit][keep]
        precision = viewing / (cloud.noise_m**2 + p.fit_error_m**2)
        bins = np.clip(((offset + p.max_offset_m) / p.bin_m).astype(np.int64), 0, self.bins - 1)
        for k in range(3):
            flat = corners[:, k] * self.bins + bins
            share = weights[:, k] * precision
            np.add.at(self.viewing, corners[:, k], weights[:, k] * viewing)
            np.add.at(self.precision, flat, share)
            np.add.at(self.offset, flat, share * offset)
            np.add.at(self.color, flat, share[:, None] * colors)

    def estimates(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per vertex: the offset (the trimmed mean within ``trim_m`` of the weighted median, shrunk
        towards 0 by its precision against ``prior_offset_m``), the colour (the same trimmed mean) and the viewing weight."""
        p = self.params
        precision = self.precision.reshape(-1, self.bins)
        cumulative = np.cumsum(precision, axis=1)
        median_bin = np.argmax(cumulative >= 0.5 * cumulative[:, -1:], axis=1)
        near = np.abs(np.arange(self.bins)[None, :] - median_bin[:, None]) <= round(p.trim_m / p.bin_m)
        kept = np.where(near, precision, 0.0).sum(axis=1)
        safe = np.maximum(kept, 1e-300)
        mean = np.where(near, self.offset.reshape(-1, self.bins), 0.0).sum(axis=1) / safe
        color = np.where(near[..., None], self.color.reshape(-1, self.bins, 3), 0.0).sum(axis=1) / safe[:, None]
        offset = mean * kept / (kept + p.prior_offset_m**-2)
        return offset, color, self.viewing


def fuse_canonical(
    clouds: Iterable[FrameCloud],
    fit: BodyFit,
    params: CanonicalParams | None = None,
    *,
    frames: int | None = None,
    on_progress: ProgressCallback | None = None,
) -> CanonicalModel:
    """Fuse a flight's actor clouds (in time order, streamed) onto the fitted body: per-vertex offsets
    and colours (progress: frames, of ``frames`` where the caller knows how many come)."""
    params = params or CanonicalParams()
    body = body_model(fit.shape)
    poses = {p.stamp_ns: p for p in fit.poses}
    samples = _Samples(len(body.vertex_colors), params)
    pending: list[tuple[FrameCloud, FittedPose]] = []
    fused = skipped = 0

    def flush() -> None:
        nonlocal fused
        vertices, _ = body.pose(np.stack([pose.rotvecs for _, pose in pending]))
        normals = vertex_normals(vertices, body.triangles)
        for (cloud, pose), actor_vertices, actor_normals in zip(pending, vertices, normals, strict=True):
            rotation, translation = pose.world_from_actor[:3, :3], pose.world_from_actor[:3, 3]
            samples.add(cloud, actor_vertices @ rotation.T + translation, actor_normals @ rotation.T, body.triangles)
            fused += 1
            report_progress(on_progress, fused + skipped, frames, "frames", phase="fusing")
        pending.clear()

    for cloud in clouds:
        pose = poses.get(cloud.stamp_ns)
        if pose is None:
            skipped += 1
            continue
        pending.append((cloud, pose))
        if len(pending) == POSE_BATCH:
            flush()
    if pending:
        flush()
    offset, color, total = samples.estimates()
    seen = total >= params.min_weight
    neighbours = _adjacency(body.triangles, len(total))
    offsets = _smoothed(np.where(seen, offset, 0.0), seen, neighbours, params.smoothing_iterations)
    colors = _filled_colors(color, seen, neighbours, params.fill_rings)
    return CanonicalModel(fit.shape, offsets, colors, np.where(seen, total, 0.0), frames=fused, skipped=skipped)


def _cast(
    vertices: np.ndarray, triangles: np.ndarray, eye: np.ndarray, directions: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each ray's first hit on the mesh (open3d's RaycastingScene): its distance (inf: a miss), triangle and barycentric weights (N, 3)."""
    from ppacap.geometry.o3d import open3d

    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.ascontiguousarray(vertices, dtype=np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    rays = np.empty((len(directions), 6), dtype=np.float32)
    rays[:, :3], rays[:, 3:] = eye, directions
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    hit_m = hits["t_hit"].numpy().astype(np.float64)
    triangle = np.where(np.isfinite(hit_m), hits["primitive_ids"].numpy().astype(np.int64), 0)
    uv = hits["primitive_uvs"].numpy().astype(np.float64)
    return hit_m, triangle, np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])


def _adjacency(triangles: np.ndarray, vertex_count: int):
    """The mesh's vertex adjacency (V x V, 1 per edge) as a scipy sparse matrix."""
    from scipy.sparse import coo_matrix

    edges = np.concatenate([triangles[:, [0, 1]], triangles[:, [1, 2]], triangles[:, [2, 0]]])
    edges = np.concatenate([edges, edges[:, ::-1]])
    matrix = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(vertex_count, vertex_count)).tocsr()
    matrix.data[:] = 1.0  # an edge shared by two triangles counts once
    return matrix


def _smoothed(offsets: np.ndarray, seen: np.ndarray, neighbours, iterations: int) -> np.ndarray:
    """Laplacian smoothing restricted to the seen vertices: each moves towards the mean of its seen neighbours."""
    mask = seen.astype(np.float64)
    count = neighbours @ mask
    for _ in range(iterations):
        mean = (neighbours @ (offsets * mask)) / np.maximum(count, 1.0)
        offsets = np.where(seen & (count > 0), (1 - SMOOTHING_STEP) * offsets + SMOOTHING_STEP * mean, offsets)
    return np.where(seen, offsets, 0.0)


def _filled_colors(colors: np.ndarray, seen: np.ndarray, neighbours, rings: int) -> np.ndarray:
    """uint8 colours: the seen vertices' own; each never-seen one the mean of coloured neighbours, ring by ring; grey beyond."""
    colors = np.where(seen[:, None], colors, 0.0)
    known = seen.copy()
    for _ in range(rings):
        count = neighbours @ known.astype(np.float64)
        grow = ~known & (count > 0)
        if not grow.any():
            break
        colors[grow] = (neighbours @ (colors * known[:, None]))[grow] / count[grow, None]
        known |= grow
    out = np.clip(np.rint(colors * 255.0), 0, 255).astype(np.uint8)
    out[~known] = UNSEEN_GREY
    return out


def write_mesh(model: CanonicalModel, path: Path) -> Path:
    """Write the model standing (``rest_vertices``) as a coloured triangle mesh, by suffix: .ply
    (binary, actor frame: x forward, y left, z up) or .glb (glTF 2.0, y up and facing +z as glTF has it)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in MESH_SUFFIXES:
        raise PpacapError(f"cannot write a mesh as {path.name!r}: give a .ply or .glb file")
    vertices, triangles = model.rest_vertices(), model.triangles
    data = _ply_bytes(vertices, triangles, model.colors) if suffix == ".ply" else _glb_bytes(vertices, triangles, model.colors)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
    except OSError as exc:
        raise PpacapError(f"cannot write {path}: {exc.strerror or exc}") from exc
    return path


def _ply_bytes(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray) -> bytes:
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment ppacap whole-body model, actor frame (x forward, y left, z up), metres\n"
        f"element vertex {len(vertices)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar red\nproperty uchar green\nproperty uchar blue\n"
        f"element face {len(triangles)}\nproperty list uchar int vertex_indices\nend_header\n"
    )
    vertex = np.empty(len(vertices), dtype=[("xyz", "<f4", 3), ("rgb", "u1", 3)])
    vertex["xyz"], vertex["rgb"] = vertices, colors
    face = np.empty(len(triangles), dtype=[("n", "u1"), ("index", "<i4", 3)])
    face["n"], face["index"] = 3, triangles
    return header.encode() + vertex.tobytes() + face.tobytes()


GLTF_FROM_ACTOR = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
"""glTF's axes (x left of the figure, y up, z its front) from the actor frame's (x forward, y left, z up)."""


def _glb_bytes(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray) -> bytes:
    """glTF 2.0 binary: one mesh, POSITION and NORMAL (float32), COLOR_0 (normalized uint8 RGBA), uint32 indices."""
    positions = (vertices @ GLTF_FROM_ACTOR.T).astype("<f4")
    normals = (vertex_normals(vertices, triangles) @ GLTF_FROM_ACTOR.T).astype("<f4")
    rgba = np.concatenate([colors, np.full((len(colors), 1), 255, dtype=np.uint8)], axis=1)
    indices = triangles.astype("<u4")
    parts = [positions.tobytes(), normals.tobytes(), rgba.tobytes(), indices.tobytes()]
    offsets = np.cumsum([0] + [len(p) for p in parts[:-1]])  # every part's length is a multiple of 4
    views = [
        {"buffer": 0, "byteOffset": int(o), "byteLength": len(p), "target": 34963 if i == 3 else 34962}
        for i, (o, p) in enumerate(zip(offsets, parts, strict=True))
    ]
    accessors = [
        {"bufferView": 0, "componentType": 5126, "count": len(vertices), "type": "VEC3",
         "min": positions.min(axis=0).tolist(), "max": positions.max(axis=0).tolist()},
        {"bufferView": 1, "componentType": 5126, "count": len(vertices), "type": "VEC3"},
        {"bufferView": 2, "componentType": 5121, "normalized": True, "count": len(vertices), "type": "VEC4"},
        {"bufferView": 3, "componentType": 5125, "count": indices.size, "type": "SCALAR"},
    ]  # fmt: skip
    document = {
        "asset": {"version": "2.0", "generator": "ppacap"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "name": "whole-body model"}],
        "meshes": [{"primitives": [{"attributes": {"POSITION": 0, "NORMAL": 1, "COLOR_0": 2}, "indices": 3, "mode": 4}]}],
        "buffers": [{"byteLength": sum(len(p) for p in parts)}],
        "bufferViews": views,
        "accessors": accessors,
    }
    text = json.dumps(document, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary = b"".join(parts)
    chunks = struct.pack("<II", len(text), 0x4E4F534A) + text + struct.pack("<II", len(binary), 0x004E4942) + binary
    return struct.pack("<III", 0x46546C67, 2, 12 + len(chunks)) + chunks


VIEWS = (
    ("front", (1.0, 0.0, 0.0), (0.0, 1.0, 0.0)),
    ("back", (-1.0, 0.0, 0.0), (0.0, -1.0, 0.0)),
    ("left", (0.0, 1.0, 0.0), (-1.0, 0.0, 0.0)),
    ("right", (0.0, -1.0, 0.0), (1.0, 0.0, 0.0)),
)
"""Each view's name, the direction from the figure to the viewer, and the image's rightward axis (actor frame)."""


def four_view_figure(
    vertices_m: np.ndarray,
    triangles: np.ndarray,
    path: Path,
    *,
    colors: np.ndarray | None = None,
    values: np.ndarray | None = None,
    value_label: str = "",
    title: str,
) -> Path:
    """A PNG of a mesh (actor frame: x forward, y left, z up) from its front, back, left and right,
    orthographic and lit from the viewer: in its vertex ``colors`` (uint8), or its per-vertex
    ``values`` through a colour map with a colour bar labelled ``value_label`` (NaN: grey)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection
    from matplotlib.colors import Normalize

    if (colors is None) == (values is None):
        raise PpacapError("four_view_figure takes either vertex colours or vertex values")
    vertices_m, triangles = np.asarray(vertices_m, dtype=np.float64), np.asarray(triangles)
    corners = vertices_m[triangles]  # (F, 3, 3)
    normals = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-15)
    colormap, norm = plt.get_cmap("viridis"), None
    if values is not None:
        face_values = np.asarray(values, dtype=np.float64)[triangles].mean(axis=1)
        finite = face_values[np.isfinite(face_values)]
        top = float(np.percentile(finite, 99)) if len(finite) else 1.0
        norm = Normalize(0.0, max(top, 1e-9))
        base = np.where(np.isfinite(face_values)[:, None], colormap(norm(np.nan_to_num(face_values)))[:, :3], UNSEEN_GREY / 255)
    else:
        base = np.asarray(colors, dtype=np.float64)[triangles].mean(axis=1) / 255.0
    up = np.array([0.0, 0.0, 1.0])
    height = np.ptp(vertices_m[:, 2])
    half_width = 0.5 * max(np.ptp(vertices_m[:, 0]), np.ptp(vertices_m[:, 1]), 1e-3) * 1.05
    figure, axes = plt.subplots(1, 4, figsize=(12.0, 5.2), layout="constrained")
    for axis, (name, toward, right) in zip(axes, VIEWS, strict=True):
        toward_v, right_v = np.array(toward), np.array(right)
        facing = normals @ toward_v
        visible = np.flatnonzero(facing > 0)
        depth = corners[visible].mean(axis=1) @ toward_v
        order = visible[np.argsort(depth, kind="stable")]  # far to near: nearer faces paint over
        light = (toward_v + 0.5 * up) / np.linalg.norm(toward_v + 0.5 * up)
        shade = 0.45 + 0.55 * np.clip(normals[order] @ light, 0.0, 1.0)
        face_colors = np.clip(base[order] * shade[:, None], 0.0, 1.0)
        polygons = np.stack([corners[order] @ right_v, corners[order] @ up], axis=-1)
        axis.add_collection(PolyCollection(list(polygons), facecolors=face_colors, edgecolors=face_colors, linewidths=0.2))
        centre = float(vertices_m.mean(axis=0) @ right_v)
        axis.set_xlim(centre - half_width, centre + half_width)
        axis.set_ylim(vertices_m[:, 2].min() - 0.02 * height, vertices_m[:, 2].max() + 0.02 * height)
        axis.set_aspect("equal")
        axis.set_axis_off()
        axis.set_title(name)
    if norm is not None:
        mappable = plt.cm.ScalarMappable(norm=norm, cmap=colormap)
        figure.colorbar(mappable, ax=list(axes), shrink=0.8, label=value_label)
    figure.suptitle(title, fontsize=11)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=120, metadata={"Title": title})
    plt.close(figure)
    return path
