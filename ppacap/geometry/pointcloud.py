"""Depth images to world-frame points (pinhole model, pixel centres at integer + 0.5)."""

from __future__ import annotations

import numpy as np


def backproject_grid(
    depth_m: np.ndarray, intrinsics: np.ndarray, world_from_camera: np.ndarray, *, stride: int = 1
) -> tuple[np.ndarray, np.ndarray]:
    """World points (H, W, 3) of every pixel of an optical-z depth image (H, W), and where valid.

    ``depth_m`` may be a subsampled image (every ``stride``-th pixel of the original, whose
    intrinsics are given): its pixel (r, c) is the original's (r * stride, c * stride).
    Valid: finite and positive depth (0 means no reading).
    """
    depth = np.asarray(depth_m, dtype=np.float64)
    h, w = depth.shape
    u = np.arange(w) * stride + 0.5
    v = np.arange(h) * stride + 0.5
    x = (u[None, :] - intrinsics[0, 2]) / intrinsics[0, 0] * depth
    y = (v[:, None] - intrinsics[1, 2]) / intrinsics[1, 1] * depth
    camera = np.stack([x, y, depth], axis=-1)
    world = camera @ world_from_camera[:3, :3].T + world_from_camera[:3, 3]
    return world, np.isfinite(depth) & (depth > 0)


def backproject(
    depth_m: np.ndarray, intrinsics: np.ndarray, world_from_camera: np.ndarray, *, mask: np.ndarray | None = None
) -> np.ndarray:
    """World points (N, 3) of the valid depth pixels, restricted to ``mask`` (H, W) when given."""
    points, valid = backproject_grid(depth_m, intrinsics, world_from_camera)
    if mask is not None:
        valid &= mask
    return points[valid]
