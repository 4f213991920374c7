"""Ray-cast RGB-D rendering of the simulated world through a camera (ppacap.geometry.camera), with seeded depth noise.

One ray through each pixel centre (docs/conventions.md: pixel centres at integer + 0.5): the
ground plane is intersected analytically, the actor with open3d's RaycastingScene on the CPU.
Outputs are aligned by construction: depth is the optical z of the first hit, color is the
actor's interpolated vertex colors with Lambertian shading (or the ground texture), the mask
marks actor pixels and ``triangle_id`` holds the actor triangle hit by each pixel (-1
elsewhere): ground-truth visibility.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ppacap.geometry.camera import CameraSpec, StereoDepthNoise, correlated_normal
from ppacap.geometry.o3d import open3d
from ppacap.geometry.transforms import invert_transform


class NoiseSampler:
    """Stereo depth noise for a stream of frames, drawn from a seeded pool.

    Drawing and smoothing two fresh 300k-pixel fields per frame would cost several ms, a large
    share of a simulated frame. The pool holds ``frames`` frames' worth of the two correlated
    fields (``correlated_normal``) as one tall image each; every frame reads a full-width window
    at a random row. Each pixel's noise has the model's distribution and correlation;
    successive frames reuse pool values at other pixels, which no consumer of a single frame
    can tell apart from fresh draws.
    """

    def __init__(self, noise: StereoDepthNoise, shape: tuple[int, int], seed: int, *, frames: int = 8) -> None:
        self.noise = noise
        self._height = shape[0]
        self._rng = np.random.default_rng(seed)
        pool_shape = ((frames + 1) * shape[0], shape[1])
        self._normal = correlated_normal(pool_shape, noise.correlation_px, self._rng)
        self._holes = correlated_normal(pool_shape, noise.correlation_px, self._rng)

    def apply(self, depth_m: np.ndarray, focal_px: float) -> np.ndarray:
        """Noisy depth (H, W) float32 for one frame, 0 = dropped."""
        row = int(self._rng.integers(0, len(self._normal) - self._height + 1))
        window = slice(row, row + self._height)
        return self.noise.apply(depth_m, focal_px, self._normal[window], self._holes[window])


@dataclass
class RenderOutput:
    """One rendered view; all arrays (H, W[, 3]) aligned pixel for pixel."""

    color: np.ndarray
    """RGB uint8."""
    depth_m: np.ndarray
    """Optical z of the first hit in metres, 0 where the ray hits nothing."""
    mask: np.ndarray
    """True on actor pixels."""
    triangle_id: np.ndarray
    """Index of the actor triangle seen by each pixel, -1 elsewhere."""


# Ground checkers (dark, dark + fine grid, light, light + fine grid) and the sky, shaded.
_PALETTE = np.array([[76, 99, 72], [87, 110, 83], [135, 135, 126], [146, 146, 137], [150, 185, 230]], dtype=np.uint8)
_SKY_INDEX = 4


_GRID_OFFSET = np.float32(4 * 4096)
"""Shifts quarter-metre cells positive so truncation floors them (valid within 4 km of the origin)."""


def ground_index(x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    """Palette index of the ground at world (x, y): 1 m checkers with a finer 0.25 m grid."""
    cx = (x_m * np.float32(4) + _GRID_OFFSET).astype(np.int32)
    cy = (y_m * np.float32(4) + _GRID_OFFSET).astype(np.int32)
    return ((((cx >> 2) + (cy >> 2)) & 1) << 1 | ((cx + cy) & 1)).astype(np.uint8)


def _actor_roi(spec: CameraSpec, camera_from_world: np.ndarray, vertices_world: np.ndarray) -> tuple[slice, slice]:
    """Pixel rows and columns that can see the actor: its bounding box's projection, or all."""
    if len(vertices_world) == 0:
        return slice(0, 0), slice(0, 0)
    low, high = vertices_world.min(0), vertices_world.max(0)
    corners = np.array(np.meshgrid(*zip(low, high), indexing="ij")).reshape(3, -1).T
    camera = corners @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    if camera[:, 2].min() < 0.05:
        return slice(0, spec.height_px), slice(0, spec.width_px)
    k = spec.intrinsics
    u = k[0, 0] * camera[:, 0] / camera[:, 2] + k[0, 2]
    v = k[1, 1] * camera[:, 1] / camera[:, 2] + k[1, 2]

    def span(low: float, high: float, size: int) -> slice:
        return slice(min(max(math.floor(low) - 1, 0), size), min(max(math.ceil(high) + 1, 0), size))

    return span(v.min(), v.max(), spec.height_px), span(u.min(), u.max(), spec.width_px)


def _world_directions(rays_camera: np.ndarray, world_from_camera: np.ndarray, rows=slice(None), cols=slice(None)) -> tuple:
    """World-frame ray directions (dx, dy, dz), each (h, w), of a window of the image."""
    rotation = world_from_camera[:3, :3].astype(np.float32)
    rx, ry, rz = (r[rows, cols] for r in rays_camera)
    return tuple(rotation[i, 0] * rx + rotation[i, 1] * ry + rotation[i, 2] * rz for i in range(3))


def _ground_t(eye: np.ndarray, dz: np.ndarray) -> np.ndarray:
    """Ray parameter of the ground z = 0 (inf where the ray does not go down to it)."""
    down = (dz < -1e-6) & (eye[2] > 0)
    with np.errstate(divide="ignore"):
        return np.where(down, np.float32(-eye[2]) / dz, np.float32(np.inf))


@dataclass
class ActorLayer:
    """The actor's pixels in one view: a window of the image and what the actor covers in it."""

    rows: slice
    cols: slice
    seen: np.ndarray
    """(h, w) True where the actor is the first hit."""
    t: np.ndarray
    """(h, w) ray parameter of the actor hit (valid where seen)."""
    color: np.ndarray
    """(h, w, 3) uint8 shaded actor color (valid where seen)."""
    triangle_id: np.ndarray
    """(h, w) actor triangle index (valid where seen)."""

    @property
    def pixels(self) -> int:
        return int(self.seen.sum())


def render_actor(
    spec: CameraSpec,
    world_from_camera: np.ndarray,
    vertices_world: np.ndarray,
    triangles: np.ndarray,
    vertex_colors: np.ndarray,
    *,
    rays_camera: np.ndarray,
) -> ActorLayer:
    """Ray-cast the actor (open3d) in the window its bounding box projects to, in front of the ground.

    No ray outside that window can hit the actor, and back faces of a closed mesh are never the
    first hit, so only front-facing triangles enter the BVH (half the build cost). The mesh must
    be closed with counter-clockwise (outward) winding, as anny's is.
    """
    rows, cols = _actor_roi(spec, invert_transform(world_from_camera), vertices_world)
    h, w = max(rows.stop - rows.start, 0), max(cols.stop - cols.start, 0)
    empty = ActorLayer(rows, cols, np.zeros((h, w), bool), np.zeros((h, w), np.float32), np.zeros((h, w, 3), np.uint8), np.full((h, w), -1))
    if h == 0 or w == 0:
        return empty
    eye = world_from_camera[:3, 3]
    vertices32 = np.ascontiguousarray(vertices_world, dtype=np.float32)
    a, b, c = (vertices32[triangles[:, i]] for i in range(3))
    facing = np.einsum("ij,ij->i", np.cross(b - a, c - a), a - eye.astype(np.float32)) < 0
    front = np.flatnonzero(facing)
    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices32), o3d.core.Tensor(triangles[front].astype(np.uint32)))
    dx, dy, dz = _world_directions(rays_camera, world_from_camera, rows, cols)
    directions = np.stack([dx.ravel(), dy.ravel(), dz.ravel()], axis=1)
    rays = np.empty((len(directions), 6), dtype=np.float32)
    rays[:, :3] = eye
    rays[:, 3:] = directions
    hits = scene.cast_rays(o3d.core.Tensor(rays))
    t_actor = hits["t_hit"].numpy()
    seen = np.isfinite(t_actor) & (t_actor < _ground_t(eye, dz).ravel())
    if not seen.any():
        return empty
    primitive = front[hits["primitive_ids"].numpy().astype(np.int64)[seen]]
    uv = hits["primitive_uvs"].numpy()[seen]
    weights = np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
    albedo = np.einsum("nk,nkc->nc", weights, vertex_colors[triangles[primitive]].astype(np.float32))
    ray = directions[seen]
    normals = hits["primitive_normals"].numpy()[seen]
    normals *= np.where((normals * ray).sum(1, keepdims=True) > 0, -1.0, 1.0).astype(np.float32)
    light = np.array([0.0, 0.0, 1.5], dtype=np.float32) - ray  # from above, behind the camera
    light /= np.linalg.norm(light, axis=1, keepdims=True)
    shade = 0.35 + 0.65 * np.clip((normals * light).sum(1, keepdims=True), 0.0, 1.0)
    color = np.zeros((h * w, 3), np.uint8)
    color[seen] = np.clip(albedo * shade, 0, 255).astype(np.uint8)
    triangle_id = np.full(h * w, -1, dtype=np.int64)
    triangle_id[seen] = primitive
    return ActorLayer(rows, cols, seen.reshape(h, w), t_actor.reshape(h, w), color.reshape(h, w, 3), triangle_id.reshape(h, w))


def compose(spec: CameraSpec, world_from_camera: np.ndarray, actor: ActorLayer, *, rays_camera: np.ndarray) -> RenderOutput:
    """The full view: ground (intersected analytically for every pixel) and sky, with the actor on top."""
    height, width = rays_camera.shape[1:]
    eye = world_from_camera[:3, 3]
    dx, dy, dz = _world_directions(rays_camera, world_from_camera)
    t_hit = _ground_t(eye, dz)
    down = np.isfinite(t_hit)
    t_plane = np.where(down, t_hit, np.float32(0))
    index = ground_index(np.float32(eye[0]) + t_plane * dx, np.float32(eye[1]) + t_plane * dy)
    color = np.take(_PALETTE, np.where(down, index, np.uint8(_SKY_INDEX)), axis=0)
    mask = np.zeros((height, width), dtype=bool)
    triangle_id = np.full((height, width), -1, dtype=np.int64)
    window = (actor.rows, actor.cols)
    mask[window] = actor.seen
    color[window][actor.seen] = actor.color[actor.seen]
    t_hit[window][actor.seen] = actor.t[actor.seen]
    triangle_id[window][actor.seen] = actor.triangle_id[actor.seen]
    depth = np.where(down | mask, t_hit * rays_camera[2], np.float32(0.0))
    return RenderOutput(color=color, depth_m=depth, mask=mask, triangle_id=triangle_id)


def render(
    spec: CameraSpec,
    world_from_camera: np.ndarray,
    vertices_world: np.ndarray,
    triangles: np.ndarray,
    vertex_colors: np.ndarray,
    *,
    rays_camera: np.ndarray | None = None,
) -> RenderOutput:
    """Render the actor mesh (V, 3) / (F, 3) with vertex colors (V, 3) uint8 over the ground z = 0."""
    rays_camera = spec.rays_camera() if rays_camera is None else rays_camera
    layer = render_actor(spec, world_from_camera, vertices_world, triangles, vertex_colors, rays_camera=rays_camera)
    return compose(spec, world_from_camera, layer, rays_camera=rays_camera)


def actor_points(
    spec: CameraSpec, world_from_camera: np.ndarray, vertices_world: np.ndarray, triangles: np.ndarray, *, rays_camera: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """What an exact depth camera sees of the actor: world points (N, 3) and their triangle ids (N,)."""
    colors = np.zeros((len(vertices_world), 3), dtype=np.uint8)
    layer = render_actor(spec, world_from_camera, vertices_world, triangles, colors, rays_camera=rays_camera)
    if layer.pixels == 0:
        return np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    dx, dy, dz = _world_directions(rays_camera, world_from_camera, layer.rows, layer.cols)
    t = layer.t[layer.seen].astype(np.float64)
    directions = np.stack([dx[layer.seen], dy[layer.seen], dz[layer.seen]], axis=1)
    return world_from_camera[:3, 3] + t[:, None] * directions, layer.triangle_id[layer.seen]
