"""Actor models for planning: a cuboid from the ground-plane pose, patches from an observed depth
image (the paper's "PPA Mesh"), and the ground-truth mesh (simulation only, for upper bounds).

A patch is a point and a unit outward normal (the paper's x_j = (p_j, n_j)), world frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ppacap.geometry.pointcloud import backproject_grid

# The default anny body's standing bounding box (1.625 m tall): 0.45 m across the shoulders and
# arms, 0.31 m from heels to toes; the cuboid keeps these proportions for any height.
WIDTH_PER_HEIGHT = 0.28
DEPTH_PER_HEIGHT = 0.19


@dataclass(frozen=True)
class Patches:
    """N planar patches: centres (N, 3) in metres, unit outward normals (N, 3) and areas (N,).

    The PPA objectives average over patches weighted by area, so a cuboid face counts by its
    size and a mesh's result does not depend on how finely it is triangulated. (The paper
    gives every patch unit area; with the cuboid's unequal faces that ranks views worse
    against the true mesh: Spearman 0.76 instead of 0.95 for front-cos, see docs/planning.md.)
    """

    centres_m: np.ndarray
    normals: np.ndarray
    areas_m2: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.centres_m)
        if self.centres_m.shape != (n, 3) or self.normals.shape != (n, 3) or self.areas_m2.shape != (n,):
            raise ValueError(
                f"patches need (N, 3) centres and normals and (N,) areas, got "
                f"{self.centres_m.shape}, {self.normals.shape} and {self.areas_m2.shape}"
            )

    @classmethod
    def empty(cls) -> Patches:
        return cls(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0))

    def is_finite(self) -> bool:
        return bool(np.isfinite(self.centres_m).all() and np.isfinite(self.normals).all() and np.isfinite(self.areas_m2).all())

    def __len__(self) -> int:
        return len(self.centres_m)


@dataclass(frozen=True)
class ActorPose:
    """The actor on the ground plane: position, heading (about +z from +x) and body height."""

    x_m: float
    y_m: float
    yaw_rad: float
    height_m: float = 1.7
    ground_z_m: float = 0.0

    @property
    def ground_m(self) -> np.ndarray:
        """The point on the ground under the actor: the centre of the safety hemisphere."""
        return np.array([self.x_m, self.y_m, self.ground_z_m])

    @property
    def look_at_m(self) -> np.ndarray:
        """The point the camera aims at: the body's centre, half its height above the ground."""
        return np.array([self.x_m, self.y_m, self.ground_z_m + 0.5 * self.height_m])

    def is_finite(self) -> bool:
        return all(math.isfinite(v) for v in (self.x_m, self.y_m, self.yaw_rad, self.height_m, self.ground_z_m))


def cuboid_patches(pose: ActorPose, *, width_m: float | None = None, depth_m: float | None = None) -> Patches:
    """The cuboid's 5 faces (front, back, left, right, top; no bottom) as patches.

    The box stands on the ground, centred on the actor, its depth along the heading; width and
    depth default to the anny body's proportions of the height.
    """
    h = pose.height_m
    w = WIDTH_PER_HEIGHT * h if width_m is None else width_m
    d = DEPTH_PER_HEIGHT * h if depth_m is None else depth_m
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    forward, left, up = np.array([c, s, 0.0]), np.array([-s, c, 0.0]), np.array([0.0, 0.0, 1.0])
    normals = np.stack([forward, -forward, left, -left, up])
    half = np.array([d / 2, d / 2, w / 2, w / 2, h / 2])[:, None]
    centres = pose.look_at_m + normals * half
    return Patches(centres_m=centres, normals=normals, areas_m2=np.array([w * h, w * h, d * h, d * h, w * d]))


def mesh_patches(vertices_m: np.ndarray, triangles: np.ndarray) -> Patches:
    """One patch per triangle of a mesh (V, 3) / (F, 3): centroid and unit normal (CCW outward)."""
    a, b, c = (vertices_m[triangles[:, i]] for i in range(3))
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    keep = length > 0
    return Patches(
        centres_m=((a + b + c) / 3)[keep],
        normals=normals[keep] / length[keep, None],
        areas_m2=0.5 * length[keep],
    )


def observed_patches(
    depth_m: np.ndarray,
    mask: np.ndarray,
    intrinsics: np.ndarray,
    world_from_camera: np.ndarray,
    *,
    stride: int = 1,
    max_edge_m: float = 0.05,
) -> Patches:
    """Triangulate the actor's depth pixels (H, W) into patches (the partial mesh of the current view, world frame).

    Each 2x2 block of valid actor pixels on the grid (every ``stride``-th pixel) gives two
    triangles, (top-left, bottom-left, top-right) and (top-right, bottom-left, bottom-right),
    all of the first kind in row-major block order, then all of the second; a triangle with an
    edge longer than ``max_edge_m`` (times the stride) spans a depth discontinuity and is
    dropped. Normals face the camera: the side that was seen. Only the mask's bounding box is
    back-projected, and each grid edge's length is computed once for the two triangles sharing it,
    so the cost follows the actor's size in the image, not the image's.
    """
    grid_mask = mask[::stride, ::stride]
    rows, cols = np.flatnonzero(grid_mask.any(axis=1)), np.flatnonzero(grid_mask.any(axis=0))
    if len(rows) == 0 or rows[-1] == rows[0] or cols[-1] == cols[0]:
        return Patches.empty()
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    k = np.array(intrinsics, dtype=float)
    k[0, 2] -= c0 * stride  # the crop's own principal point: its pixel (0, 0) is the grid's (r0, c0)
    k[1, 2] -= r0 * stride
    points, valid = backproject_grid(depth_m[::stride, ::stride][r0:r1, c0:c1], k, world_from_camera, stride=stride)
    valid &= grid_mask[r0:r1, c0:c1]
    limit = max_edge_m * stride
    across = np.linalg.norm(points[:, 1:] - points[:, :-1], axis=2) <= limit  # (h, w-1): left-right edges
    down = np.linalg.norm(points[1:] - points[:-1], axis=2) <= limit  # (h-1, w): top-bottom edges
    diagonal = np.linalg.norm(points[1:, :-1] - points[:-1, 1:], axis=2) <= limit  # (h-1, w-1): top-right to bottom-left
    tl, tr, bl, br = valid[:-1, :-1], valid[:-1, 1:], valid[1:, :-1], valid[1:, 1:]
    first = tl & bl & tr & down[:, :-1] & diagonal & across[:-1]
    second = tr & bl & br & diagonal & across[1:] & down[:, 1:]
    a = np.concatenate([points[:-1, :-1][first], points[:-1, 1:][second]])
    b = np.concatenate([points[1:, :-1][first], points[1:, :-1][second]])
    c = np.concatenate([points[:-1, 1:][first], points[1:, 1:][second]])
    normals = np.cross(b - a, c - a)
    length = np.linalg.norm(normals, axis=1)
    keep = length > 0
    centres, normals, length = ((a + b + c) / 3)[keep], normals[keep] / length[keep, None], length[keep]
    facing = np.einsum("ij,ij->i", normals, world_from_camera[:3, 3] - centres) >= 0
    return Patches(centres_m=centres, normals=np.where(facing[:, None], normals, -normals), areas_m2=0.5 * length)
