"""The simulated actor's body: the anny parametric human model, posed by the gait, in the actor frame.

anny (NAVER LABS, Apache-2.0) ships its mesh (13,718 vertices, 27,420 triangles), a 104-bone rig
and a COCO keypoint regressor. Its first use on a machine builds a cache (minutes); after that
the model loads in seconds. ppacap loads it once per process (``anny_model``).

Frames: anny's rest frame has x to the actor's left, y backwards, z up, origin at the pelvis.
The actor frame (docs/conventions.md) has x forward, y left, z up, origin on the ground below the
pelvis: ``actor_from_anny`` is a yaw of +90 degrees plus the rest pelvis height.
"""

from __future__ import annotations

import contextlib
import fcntl
import functools
import hashlib
import importlib.metadata
import io
import math
import os
import sys
import warnings
import zipfile
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from ppacap.messages.ppacap import COCO_KEYPOINTS, NamedValue
from ppacap.pipeline.cache import default_cache_dir
from ppacap.sim.gait import DRIVEN_BONES

PHENOTYPES = ("gender", "age", "muscle", "weight", "height", "proportions")
ACTOR_FROM_ANNY_ROTATION = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
POSE_BATCH = 8
"""Poses per model evaluation: batching makes anny about 4x cheaper per pose than one at a time."""


@contextlib.contextmanager
def _native_stderr_silenced():
    """Discard what native code writes to file descriptor 2 (Python exceptions still propagate)."""
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, OSError, io.UnsupportedOperation):
        yield
        return
    saved, devnull = os.dup(fd), os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, fd)
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        os.close(devnull)


@functools.cache
def _anny():
    """The anny package, imported quietly: its skinning library (warp) initializes on import and
    prints a banner (and, on machines without a GPU, a CUDA-driver notice from native code when
    the model is built)."""
    import warp

    warp.config.log_level = warp.LOG_ERROR
    with warnings.catch_warnings(), _native_stderr_silenced():
        warnings.simplefilter("ignore")
        import anny
    return anny


@functools.cache
def anny_model():
    """The anny model (float64, local-ref pose parameters), loaded once per process."""
    import torch

    anny = _anny()
    with _anny_cache_lock(), warnings.catch_warnings(), _native_stderr_silenced():  # warp probes for CUDA here
        warnings.simplefilter("ignore")
        model = anny.Anny()
    model.requires_grad_(False)
    torch.set_grad_enabled(False)
    return model


def anny_cache_ready() -> bool:
    """Whether anny's cache exists on this machine (without it, the first load takes minutes)."""
    root = _anny().paths.get_anny_cache_path()
    return root.is_dir() and any(path.is_file() for path in root.rglob("*"))


@contextlib.contextmanager
def _anny_cache_lock():
    """Held while anny loads: exclusive while it builds its cache, shared once the cache exists.

    Processes that start at once on a new machine (parallel tests, two flights) then build the
    cache once, and none reads a cache that another is still writing."""
    root = _anny().paths.get_anny_cache_path()
    mode = fcntl.LOCK_SH if anny_cache_ready() else fcntl.LOCK_EX
    try:
        root.parent.mkdir(parents=True, exist_ok=True)
        handle = open(root.with_name(root.name + ".lock"), "a")  # noqa: SIM115 (closed below)
    except OSError:  # a read-only cache directory: nobody builds a cache there
        yield
        return
    with handle:
        fcntl.flock(handle, mode)
        yield


@functools.cache
def anny_version() -> str:
    return importlib.metadata.version("anny")


@dataclass(frozen=True)
class BodyShape:
    """anny phenotype parameters, each in [0, 1] (0.5 is the model's average)."""

    gender: float = 0.5
    age: float = 0.5
    muscle: float = 0.5
    weight: float = 0.5
    height: float = 0.5
    proportions: float = 0.5

    def __post_init__(self) -> None:
        for name in PHENOTYPES:
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"body shape {name}={value} is outside [0, 1]")

    def as_named_values(self) -> list[NamedValue]:
        return [NamedValue(name=name, value=getattr(self, name)) for name in PHENOTYPES]

    @classmethod
    def from_named_values(cls, values: list[NamedValue]) -> BodyShape:
        return cls(**{v.name: v.value for v in values})


# Garment of each bone's skin (by bone-name prefix), for vertex colors and the surface detail.
_SKIN, _SHIRT, _TROUSERS, _SHOES, _HAIR = (225, 180, 150), (40, 90, 170), (55, 55, 65), (30, 25, 20), (60, 40, 25)
_GARMENTS = (
    (("toe", "foot"), _SHOES),
    (("pelvis", "upperleg", "lowerleg"), _TROUSERS),
    (("spine", "clavicle", "shoulder", "upperarm", "breast", "root"), _SHIRT),
    (("head", "eye", "neck", "lowerarm", "wrist", "finger", "metacarpal"), _SKIN),
)


def _garment(bone_label: str) -> tuple[int, int, int]:
    """The garment colour of a bone's skin (skin when no prefix matches)."""
    for prefixes, color in _GARMENTS:
        if bone_label.startswith(prefixes):
            return color
    return _SKIN


def _smoothstep(u: np.ndarray) -> np.ndarray:
    """0 below 0, 1 above 1, a C1 ramp between."""
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _mesh_graph(vertices: np.ndarray, triangles: np.ndarray):
    """The mesh's edges as a sparse graph weighted by edge length (metres), for distances along the surface."""
    from scipy.sparse import coo_matrix

    edges = np.unique(np.sort(triangles[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    lengths = np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)
    return coo_matrix((lengths, (edges[:, 0], edges[:, 1])), shape=(len(vertices),) * 2).tocsr()


@dataclass(frozen=True)
class SurfaceDetail:
    """Loose clothing and hair on the simulated actor: smooth, seeded offsets along the vertex normals.

    No anny shape expresses them (they vary at 5-15 cm scales and in sign), so a body-model fit
    scored against the detailed surface cannot look perfect for the wrong reason."""

    amplitude_m: float = 0.03
    """The largest |offset|."""
    seed: int = 0

    COVER_RAMP_M: ClassVar[float] = 0.12
    """Clothing fades in over this distance along the surface from bare skin and shoes."""
    BUMPS: ClassVar[int] = 80
    """Signed Gaussian bumps (folds, hair volume) per body, centred on the clothes and hair."""
    BUMP_RADIUS_M: ClassVar[tuple[float, float]] = (0.05, 0.15)
    """A bump's radius (twice its Gaussian's standard deviation), uniform in this range."""

    def __post_init__(self) -> None:
        if not (math.isfinite(self.amplitude_m) and self.amplitude_m > 0.0):
            raise ValueError(f"surface detail amplitude {self.amplitude_m} m is not positive (no detail: None)")

    def offsets(self, rest_vertices: np.ndarray, *, triangles: np.ndarray, dominant_bones: list[str]) -> np.ndarray:
        """Signed offsets (V,) in metres along the vertex normals of the anny rest mesh (anny frame, z up, y back).

        Clothing where the shirt and trousers are (by each vertex's dominant bone), looser lower down
        and tight at a waistband; hair on the top and back of the head; signed Gaussian bumps (folds)
        on both, by distance along the surface so that a bump on a thigh stays off the hand beside it.
        Bare skin and shoes stay at 0 (the soles on the ground, the hands and face bare).
        """
        from scipy.sparse.csgraph import dijkstra

        y, z = rest_vertices[:, 1], rest_vertices[:, 2]
        garments = np.array([_garment(label) for label in dominant_bones])
        bare = np.all((garments == _SKIN) | (garments == _SHOES), axis=1)
        graph = _mesh_graph(rest_vertices, triangles)
        to_bare = dijkstra(graph, directed=False, indices=np.flatnonzero(bare), min_only=True, limit=self.COVER_RAMP_M)
        cover = np.where(bare, 0.0, _smoothstep(to_bare / self.COVER_RAMP_M))
        bottom, top = z.min(), z.max()
        height = top - bottom
        shoulder, waist = bottom + 0.84 * height, bottom + 0.515 * height
        lower = np.clip((shoulder - z) / (shoulder - bottom), 0.0, 1.0)
        cloth = cover * (0.3 + 0.3 * lower - 0.2 * np.exp(-0.5 * ((z - waist) / 0.04) ** 2))
        head = np.array([label.startswith(("head", "eye")) for label in dominant_bones])
        head_bottom = z[head].min()
        centre = np.array([0.0, y[head].mean(), head_bottom + 0.6 * (top - head_bottom)])
        up_back = np.array([0.0, 0.55, 1.0]) / math.hypot(0.55, 1.0)
        direction = rest_vertices - centre
        direction /= np.linalg.norm(direction, axis=1, keepdims=True)
        eyes = np.array([label.startswith("eye") for label in dominant_bones])
        hair_cover = _smoothstep((direction @ up_back + 0.3) / 1.3) * _smoothstep((z - centre[2] + 0.1) / 0.1) * (1.0 - cover) * ~eyes
        hair = hair_cover * (0.7 + 0.3 * _smoothstep((z - top + 0.08) / 0.08))
        covered = np.clip(cover + hair_cover, 0.0, 1.0)
        corners = rest_vertices[triangles]
        face_area = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
        weight = np.bincount(triangles.ravel(), np.repeat(face_area / 3.0, 3), minlength=len(rest_vertices)) * covered
        rng = np.random.default_rng(self.seed)
        centres = rng.choice(len(rest_vertices), self.BUMPS, p=weight / weight.sum())
        radius = rng.uniform(*self.BUMP_RADIUS_M, self.BUMPS)[:, None]
        sigma = radius / 2.0
        heights = rng.uniform(-0.5, 0.5, self.BUMPS)[:, None] * np.sqrt(radius / self.BUMP_RADIUS_M[1])  # small bumps lower: no steep folds
        along = dijkstra(graph, directed=False, indices=centres, limit=4.0 * sigma.max())
        bumps = covered * (heights * np.exp(-0.5 * (np.minimum(along, 1.0) / sigma) ** 2)).sum(0)
        offsets = cloth + hair + bumps
        return offsets * (self.amplitude_m / np.abs(offsets).max())


def surface_detail(amplitude_m: float, *, seed: int) -> SurfaceDetail | None:
    """The surface detail of a setting: None (the bare anny body) at 0."""
    return None if amplitude_m == 0.0 else SurfaceDetail(amplitude_m, seed)


@dataclass
class BodyModel:
    """anny for one body shape: posed meshes, keypoints and vertex colors in the actor frame.

    With ``detail``, every posed vertex is displaced along its posed vertex normal by its offset
    (``SurfaceDetail.offsets``, computed once on the rest mesh): the simulated actor's clothing and hair.
    """

    shape: BodyShape = field(default_factory=BodyShape)
    color_seed: int = 0
    detail: SurfaceDetail | None = None

    def __post_init__(self) -> None:
        import torch

        model = anny_model()
        self._model = model
        self._torch = torch
        self._bone_index = [model.bone_labels.index(name) for name in DRIVEN_BONES]
        self._phenotypes = {name: torch.tensor([getattr(self.shape, name)], dtype=model.dtype) for name in PHENOTYPES}
        self._rest_batches: dict[int, dict] = {}
        self.triangles = model.get_triangular_faces().numpy().astype(np.int64)
        self._keypoints = _anny().KeypointsRegressor.coco(model, labels=list(COCO_KEYPOINTS))
        rest = model(phenotype_kwargs=self._phenotypes)
        rest_vertices = rest["vertices"][0].numpy()
        self.rest_vertices = rest_vertices
        """The bare body's rest mesh (V, 3), anny frame: what the surface detail is computed on."""
        heads = rest["bone_poses"][0, :, :3, 3].numpy()
        labels = model.bone_labels
        self.ground_offset_m = float(-rest_vertices[:, 2].min())
        """Height of anny's origin (the pelvis) above the ground when standing (the soles carry no detail)."""
        hip, ankle = heads[labels.index("upperleg01.L")], heads[labels.index("foot.L")]
        self.leg_length_m = float(np.hypot(hip[1] - ankle[1], hip[2] - ankle[2]))
        """Hip-to-ankle distance in the sagittal plane, the gait's pendulum length."""
        self.dominant_bones = [labels[i] for i in self._dominant_bone_indices()]
        """The label of the bone that dominates each vertex's skinning (V,)."""
        detail = self.detail
        self.vertex_offsets_m = (
            None if detail is None else detail.offsets(rest_vertices, triangles=self.triangles, dominant_bones=self.dominant_bones)
        )
        """The surface detail's offset of each vertex along its normal (V,), or None for the bare body."""
        self.height_m = float(self._detailed(rest_vertices[None])[0, :, 2].max() + self.ground_offset_m)
        self.vertex_colors = self._colors(rest_vertices)
        self.preview_vertex_index, self.preview_triangles = self._preview(rest_vertices)

    def _preview(self, rest_vertices: np.ndarray, triangles: int = 3000) -> tuple[np.ndarray, np.ndarray]:
        """A decimated copy of the mesh for viewing, as indices into the full mesh's vertices.

        Decimating once at rest and reusing the topology makes a posed preview a plain gather.
        Decimating takes half a second, so the result is kept in ppacap's cache directory, by
        the rest mesh's bytes and open3d's version (``_decimated`` is what it holds).
        """
        digest = hashlib.sha256(rest_vertices.tobytes() + self.triangles.tobytes())
        digest.update(f"{triangles} open3d {importlib.metadata.version('open3d')}".encode())
        path = default_cache_dir() / "body-preview" / f"{digest.hexdigest()}.npz"
        with contextlib.suppress(OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile), np.load(path) as cached:
            return cached["vertex_index"], cached["triangles"]
        vertex_index, small_triangles = self._decimated(rest_vertices, triangles)
        with contextlib.suppress(OSError):  # a read-only cache: decimate again next time
            path.parent.mkdir(parents=True, exist_ok=True)
            partial = path.with_name(f"{path.stem}.{os.getpid()}.partial.npz")
            np.savez(partial, vertex_index=vertex_index, triangles=small_triangles)
            os.replace(partial, path)
        return vertex_index, small_triangles

    def _decimated(self, rest_vertices: np.ndarray, triangles: int) -> tuple[np.ndarray, np.ndarray]:
        """open3d's quadric decimation of the rest mesh to ``triangles``, its vertices as the nearest full-mesh ones."""
        from ppacap.geometry.o3d import open3d

        o3d = open3d()
        mesh = o3d.geometry.TriangleMesh(
            o3d.utility.Vector3dVector(rest_vertices), o3d.utility.Vector3iVector(self.triangles.astype(np.int32))
        )
        small = mesh.simplify_quadric_decimation(triangles)
        tree = o3d.geometry.KDTreeFlann(mesh)
        nearest = np.array([tree.search_knn_vector_3d(point, 1)[1][0] for point in np.asarray(small.vertices)])
        return nearest.astype(np.int64), np.asarray(small.triangles).astype(np.int64)

    def _dominant_bone_indices(self) -> np.ndarray:
        """(V,) the index of the bone with the largest skinning weight of each vertex."""
        model = self._model
        return model.vertex_bone_indices.numpy()[np.arange(model.vertex_bone_indices.shape[0]), model.vertex_bone_weights.numpy().argmax(1)]

    def _colors(self, rest_vertices: np.ndarray) -> np.ndarray:
        """(V, 3) uint8: garment by dominant bone, with stripes and seeded noise as texture."""
        colors = np.array([_garment(label) for label in self.dominant_bones], dtype=np.float64)
        z = rest_vertices[:, 2]
        shirt = np.all(colors == _SHIRT, axis=1)
        colors[shirt] = np.where((np.floor(z[shirt] / 0.05) % 2)[:, None] > 0, colors[shirt], [220, 220, 225])
        top = z > rest_vertices[:, 2].max() - 0.09
        back_of_head = top & (rest_vertices[:, 1] > -0.05)
        colors[back_of_head] = _HAIR
        rng = np.random.default_rng(self.color_seed)
        colors += rng.normal(0.0, 10.0, colors.shape)
        return np.clip(colors, 0, 255).astype(np.uint8)

    def _anny_vertices(self, rotvecs: np.ndarray) -> tuple:
        torch = self._torch
        model = self._model
        batch = len(rotvecs)
        import roma

        transforms = torch.eye(4, dtype=model.dtype).repeat(batch, model.bone_count, 1, 1)
        transforms[:, self._bone_index, :3, :3] = roma.rotvec_to_rotmat(torch.from_numpy(rotvecs))
        rest = self._rest_batch(batch)
        bone_transforms, bone_poses = model.get_bone_transforms(transforms, rest["rest_bone_poses"])
        vertices = model.get_skinned_vertices(bone_transforms=bone_transforms, rest_vertices=rest["rest_vertices"])
        output = {**rest, "vertices": vertices, "bone_poses": bone_poses}
        return vertices.numpy(), self._keypoints(output).numpy()

    def _rest_batch(self, batch: int) -> dict:
        """anny's rest model (vertices, bone heads and poses) of this shape for a batch: what every
        forward pass recomputes from the fixed shape, half of its cost, kept to pose the same bits faster."""
        if batch not in self._rest_batches:
            phenotypes = {k: v.expand(batch) for k, v in self._phenotypes.items()}
            rest = self._model(phenotype_kwargs=phenotypes)
            self._rest_batches[batch] = {key: rest[key] for key in ("rest_vertices", "rest_bone_heads", "rest_bone_poses")}
        return self._rest_batches[batch]

    def pose(self, rotvecs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Actor-frame vertices (B, V, 3) and COCO keypoints (B, 17, 3) for rotation vectors (B, J, 3).

        The model always runs on batches of exactly POSE_BATCH poses (padded), because its
        results change in the last bits with the batch size; this way a pose gives the same
        mesh bit for bit whether it was posed alone (``regenerate``) or with others.
        """
        rotvecs = np.asarray(rotvecs, dtype=np.float64).reshape(-1, len(DRIVEN_BONES), 3)
        parts = []
        for start in range(0, len(rotvecs), POSE_BATCH):
            batch = rotvecs[start : start + POSE_BATCH]
            padded = np.concatenate([batch, np.repeat(batch[-1:], POSE_BATCH - len(batch), axis=0)])
            vertices, keypoints = self._anny_vertices(padded)
            parts.append((self._detailed(vertices)[: len(batch)], keypoints[: len(batch)]))
        vertices = np.concatenate([p[0] for p in parts])
        keypoints = np.concatenate([p[1] for p in parts])
        offset = np.array([0.0, 0.0, self.ground_offset_m])
        return vertices @ ACTOR_FROM_ANNY_ROTATION.T + offset, keypoints @ ACTOR_FROM_ANNY_ROTATION.T + offset

    def _detailed(self, vertices: np.ndarray) -> np.ndarray:
        """Meshes (B, V, 3) with the surface detail: each vertex moved along its vertex normal by its offset."""
        if self.vertex_offsets_m is None:
            return vertices
        return vertices + self.vertex_offsets_m[:, None] * vertex_normals(vertices, self.triangles)


NAMED_SHAPES: dict[str, BodyShape] = {
    "average": BodyShape(),
    "tall-male": BodyShape(gender=1.0, height=0.9, muscle=0.7),
    "short-female": BodyShape(gender=0.0, height=0.15, weight=0.3),
}
"""The body shapes the evaluation commands sweep over, by name."""


@functools.lru_cache(maxsize=8)
def body_model(shape: BodyShape = BodyShape(), color_seed: int = 0, detail: SurfaceDetail | None = None) -> BodyModel:
    """A shared BodyModel per (shape, color seed, surface detail): building one takes about a second."""
    return BodyModel(shape, color_seed=color_seed, detail=detail)


def triangle_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Unit outward normals (F, 3) of a mesh's triangles (counter-clockwise winding)."""
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    normals = np.cross(b - a, c - a)
    return normals / np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-15)


def vertex_normals(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals (..., V, 3) of meshes (..., V, 3) sharing ``triangles`` (F, 3)."""
    meshes = np.asarray(vertices, dtype=np.float64).reshape(-1, *np.shape(vertices)[-2:])
    count, size = meshes.shape[:2]
    a, b, c = (meshes[:, triangles[:, i]] for i in range(3))
    face = np.cross(b - a, c - a)  # (B, F, 3), twice the area along the normal
    corner = (np.arange(count)[:, None, None] * size + triangles[None]).reshape(-1)  # each face's three corners
    summed = np.stack(
        [np.bincount(corner, np.repeat(face[..., k], 3, axis=1).reshape(-1), minlength=count * size) for k in range(3)], axis=-1
    ).reshape(meshes.shape)
    return (summed / np.maximum(np.linalg.norm(summed, axis=-1, keepdims=True), 1e-15)).reshape(np.shape(vertices))
