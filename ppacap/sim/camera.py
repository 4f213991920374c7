"""Pinhole RGB-D camera presets and ray-cast rendering of the actor and a textured ground.

Rendering uses open3d's RaycastingScene on the CPU: one ray through each pixel centre
(docs/conventions.md: pixel centres at integer + 0.5). Outputs are aligned by construction:
depth is the optical z of the first hit, color is the actor's interpolated vertex colors (or the
ground texture) with simple Lambertian shading, the mask marks actor pixels and ``triangle_id``
holds the actor triangle hit by each pixel (-1 elsewhere): ground-truth visibility.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from ppacap.messages.foxglove import CameraCalibration, Time
from ppacap.o3d import open3d
from ppacap.transforms import invert_transform


@dataclass(frozen=True)
class StereoDepthNoise:
    """Active-stereo depth error: RMS sigma_z = z^2 * subpixel / (f_px * baseline_m).

    Defaults are the Intel RealSense D435's: 50 mm baseline and a subpixel RMS of 0.08, the
    figure Intel gives for a well-textured scene ("Best-Known-Methods for Tuning Intel RealSense
    D400 Depth Cameras", depth RMS error formula). Readings beyond ``max_range_m`` or closer than
    ``min_range_m`` are dropped, and ``dropout`` of the remaining pixels at random.
    """

    baseline_m: float = 0.050
    subpixel: float = 0.08
    min_range_m: float = 0.2
    max_range_m: float = 10.0
    dropout: float = 0.01

    def sigma_m(self, depth_m: np.ndarray, focal_px: float) -> np.ndarray:
        return depth_m**2 * self.subpixel / (focal_px * self.baseline_m)

    def apply(self, depth_m: np.ndarray, focal_px: float, rng: np.random.Generator) -> np.ndarray:
        """Noisy depth; dropped readings are 0."""
        noisy = depth_m + rng.standard_normal(depth_m.shape) * self.sigma_m(depth_m, focal_px)
        keep = (depth_m >= self.min_range_m) & (depth_m <= self.max_range_m) & (rng.random(depth_m.shape) >= self.dropout)
        return np.where(keep & (depth_m > 0), noisy, 0.0)


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera: image size, horizontal field of view (square pixels) and frame rate."""

    width_px: int
    height_px: int
    hfov_rad: float
    rate_hz: float
    noise: StereoDepthNoise | None = None

    @property
    def focal_px(self) -> float:
        return (self.width_px / 2) / math.tan(self.hfov_rad / 2)

    @property
    def vfov_rad(self) -> float:
        return 2 * math.atan((self.height_px / 2) / self.focal_px)

    @property
    def intrinsics(self) -> np.ndarray:
        """K (3, 3); the principal point is the image centre."""
        f = self.focal_px
        return np.array([[f, 0.0, self.width_px / 2], [0.0, f, self.height_px / 2], [0.0, 0.0, 1.0]])

    def calibration(self, stamp_ns: int, frame_id: str = "camera") -> CameraCalibration:
        k = self.intrinsics
        return CameraCalibration(
            timestamp=Time.from_ns(stamp_ns),
            frame_id=frame_id,
            width=self.width_px,
            height=self.height_px,
            D=[0.0] * 5,
            K=k.ravel().tolist(),
            P=np.hstack([k, np.zeros((3, 1))]).ravel().tolist(),
        )

    def rays_camera(self) -> np.ndarray:
        """Unit ray directions (H, W, 3) in the optical frame through every pixel centre."""
        u, v = np.meshgrid(np.arange(self.width_px) + 0.5, np.arange(self.height_px) + 0.5)
        k = self.intrinsics
        rays = np.stack([(u - k[0, 2]) / k[0, 0], (v - k[1, 2]) / k[1, 1], np.ones_like(u)], -1)
        return rays / np.linalg.norm(rays, axis=-1, keepdims=True)


class CameraPreset(str, Enum):
    D435 = "d435"
    PAPER = "paper"

    def spec(self) -> CameraSpec:
        if self is CameraPreset.D435:
            # 69.4 degrees is the D435 color sensor's horizontal field of view; at 640x480 with
            # square pixels the vertical one is about 54.5 degrees (42.5 is the 16:9 modes').
            return CameraSpec(640, 480, math.radians(69.4), 15.0, noise=StereoDepthNoise())
        return CameraSpec(1920, 1080, math.radians(90.0), 15.0, noise=None)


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


def ground_index(x_m: np.ndarray, y_m: np.ndarray) -> np.ndarray:
    """Palette index of the ground at world (x, y): 1 m checkers with a finer 0.25 m grid."""
    cx = np.floor(x_m * 4).astype(np.int32)
    cy = np.floor(y_m * 4).astype(np.int32)
    return ((((cx >> 2) + (cy >> 2)) & 1) << 1 | ((cx + cy) & 1)).astype(np.uint8)


def _actor_roi(spec: CameraSpec, camera_from_world: np.ndarray, vertices_world: np.ndarray) -> tuple[slice, slice]:
    """Pixel rows and columns that can see the actor: its bounding box's projection, or all."""
    full = (slice(0, spec.height_px), slice(0, spec.width_px))
    if len(vertices_world) == 0:
        return slice(0, 0), slice(0, 0)
    low, high = vertices_world.min(0), vertices_world.max(0)
    corners = np.array([[x, y, z] for x in (low[0], high[0]) for y in (low[1], high[1]) for z in (low[2], high[2])])
    camera = corners @ camera_from_world[:3, :3].T + camera_from_world[:3, 3]
    if np.any(camera[:, 2] < 0.05):
        return full
    k = spec.intrinsics
    u = k[0, 0] * camera[:, 0] / camera[:, 2] + k[0, 2]
    v = k[1, 1] * camera[:, 1] / camera[:, 2] + k[1, 2]
    cols = slice(int(np.clip(np.floor(u.min()) - 1, 0, spec.width_px)), int(np.clip(np.ceil(u.max()) + 1, 0, spec.width_px)))
    rows = slice(int(np.clip(np.floor(v.min()) - 1, 0, spec.height_px)), int(np.clip(np.ceil(v.max()) + 1, 0, spec.height_px)))
    return rows, cols


def render(
    spec: CameraSpec,
    world_from_camera: np.ndarray,
    vertices_world: np.ndarray,
    triangles: np.ndarray,
    vertex_colors: np.ndarray,
    *,
    rays_camera: np.ndarray | None = None,
) -> RenderOutput:
    """Render the actor mesh (V, 3) / (F, 3) with vertex colors (V, 3) uint8 over the ground z = 0.

    The ground is intersected analytically for every pixel; the actor is ray cast (open3d) only
    for the pixels inside its bounding box's projection, since no other ray can hit it.
    """
    rays_camera = spec.rays_camera() if rays_camera is None else rays_camera
    height, width = rays_camera.shape[:2]
    rotation = world_from_camera[:3, :3].astype(np.float32)
    eye = world_from_camera[:3, 3]
    directions = rays_camera.astype(np.float32) @ rotation.T  # (H, W, 3)
    depth_per_t = rays_camera[..., 2]

    down = (directions[..., 2] < -1e-6) & (eye[2] > 0)
    with np.errstate(divide="ignore"):
        t_ground = np.where(down, np.float32(-eye[2]) / directions[..., 2], np.float32(np.inf))
    t_plane = np.where(down, t_ground, np.float32(0))
    index = ground_index(eye[0] + t_plane * directions[..., 0], eye[1] + t_plane * directions[..., 1])
    color = np.take(_PALETTE, np.where(down, index, np.uint8(_SKY_INDEX)), axis=0)
    t_hit = t_ground.copy()
    mask = np.zeros((height, width), dtype=bool)
    triangle_id = np.full((height, width), -1, dtype=np.int64)

    rows, cols = _actor_roi(spec, invert_transform(world_from_camera), vertices_world)
    if rows.stop > rows.start and cols.stop > cols.start:
        o3d = open3d()
        scene = o3d.t.geometry.RaycastingScene()
        scene.add_triangles(
            o3d.core.Tensor(np.ascontiguousarray(vertices_world, dtype=np.float32)),
            o3d.core.Tensor(np.ascontiguousarray(triangles, dtype=np.uint32)),
        )
        roi_dirs = directions[rows, cols].reshape(-1, 3)
        rays = np.empty((len(roi_dirs), 6), dtype=np.float32)
        rays[:, :3] = eye
        rays[:, 3:] = roi_dirs
        hits = scene.cast_rays(o3d.core.Tensor(rays))
        t_actor = hits["t_hit"].numpy()
        roi_ground = t_ground[rows, cols].reshape(-1)
        seen = np.isfinite(t_actor) & (t_actor < roi_ground)
        if seen.any():
            primitive = hits["primitive_ids"].numpy().astype(np.int64)[seen]
            uv = hits["primitive_uvs"].numpy()[seen]
            weights = np.column_stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]])
            albedo = np.einsum("nk,nkc->nc", weights, vertex_colors[triangles[primitive]].astype(np.float32))
            ray = roi_dirs[seen]
            normals = hits["primitive_normals"].numpy()[seen]
            normals *= np.where((normals * ray).sum(1, keepdims=True) > 0, -1.0, 1.0).astype(np.float32)
            light = np.array([0.0, 0.0, 1.5], dtype=np.float32) - ray  # from above, behind the camera
            light /= np.linalg.norm(light, axis=1, keepdims=True)
            shade = 0.35 + 0.65 * np.clip((normals * light).sum(1, keepdims=True), 0.0, 1.0)
            roi_color = color[rows, cols].reshape(-1, 3)
            roi_color[seen] = np.clip(albedo * shade, 0, 255).astype(np.uint8)
            color[rows, cols] = roi_color.reshape(rows.stop - rows.start, cols.stop - cols.start, 3)
            roi_t = roi_ground.copy()
            roi_t[seen] = t_actor[seen]
            t_hit[rows, cols] = roi_t.reshape(rows.stop - rows.start, -1)
            roi_mask = np.zeros(len(seen), dtype=bool)
            roi_mask[seen] = True
            mask[rows, cols] = roi_mask.reshape(rows.stop - rows.start, -1)
            roi_ids = np.full(len(seen), -1, dtype=np.int64)
            roi_ids[seen] = primitive
            triangle_id[rows, cols] = roi_ids.reshape(rows.stop - rows.start, -1)
    depth = np.where(np.isfinite(t_hit), t_hit * depth_per_t, 0.0)
    return RenderOutput(
        color=color,
        depth_m=depth,
        mask=mask,
        triangle_id=triangle_id,
    )
