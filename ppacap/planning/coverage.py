"""What the capture still lacks: how well each patch of the actor has been observed so far, in the actor's own frame.

The ppa-complete planner's memory (issue 20). The actor is an elliptic cylinder with the planning
cuboid's depth (along the heading), width and height, cut into ``sectors`` around and ``bands`` up,
plus its top: patches with continuous normals, so the weighted objective turns smoothly as the
camera orbits (the cuboid's 4 side normals would not). Each frame adds to a patch what the view was
worth to it, in seconds of a frontal view from the safety radius::

    worth_j = dt * max(0, cos b_j) * (R_safe / d_j)^2       (zero unless c_j projects inside the detection box)

which is the view's pixel density on the patch (f^2 cos b / d^2) over that of the reference view:
what a camera actually resolves of it, so a grazing or distant look counts little. A patch's lack is
``exp(-observed_s / saturation_s)``: 1 for a patch never seen, 1/e after ``saturation_s`` seconds'
worth. The planner weights each patch's PPA term by ``(1 - completeness) + completeness * lack``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import Field

from ppacap.messages.ppacap import CoverageState
from ppacap.pipeline.stage import Params
from ppacap.planning.models import DEPTH_PER_HEIGHT, WIDTH_PER_HEIGHT, ActorPose, Patches

MAX_FRAME_GAP_S = 0.25
"""A gap between observed frames counts at most this long (a dropped stretch is not a long look)."""


class CoverageParams(Params):
    """The ppa-complete planner's memory and the weight it gives to what the capture still lacks."""

    completeness: float = Field(
        0.9, ge=0.0, le=1.0,
        description="ppa-complete: weight of what each patch still lacks against plain PPA (0: the paper's PPA on the same patches, 1: only the lack)",
    )  # fmt: skip
    saturation_s: float = Field(
        2.0, gt=0.0, description="ppa-complete: seconds of frontal view from the safety radius after which a patch's lack is down to 1/e"
    )
    sectors: int = Field(16, ge=4, le=64, description="ppa-complete: patches around the actor's elliptic cylinder")
    bands: int = Field(3, ge=1, le=16, description="ppa-complete: patches up the actor's elliptic cylinder (plus one on top)")


@dataclass(frozen=True)
class CoverageLayout:
    """The memory's patches in the actor frame (x along the heading, z up, origin on the ground under the actor)."""

    patches: Patches
    sectors: int
    bands: int

    @classmethod
    def of(cls, *, height_m: float, sectors: int, bands: int) -> CoverageLayout:
        """Sector k, band m is patch ``k * bands + m`` (sector 0 faces the heading, counter-clockwise); the top is the last."""
        a, b = DEPTH_PER_HEIGHT * height_m / 2, WIDTH_PER_HEIGHT * height_m / 2  # semi-axes: forward, left
        phi = np.arange(sectors) * (2 * math.pi / sectors)  # sector 0 centred on the heading
        z = (np.arange(bands) + 0.5) * (height_m / bands)
        rim = np.stack([a * np.cos(phi), b * np.sin(phi)], axis=1)
        outward = np.stack([np.cos(phi) / a, np.sin(phi) / b], axis=1)
        outward /= np.linalg.norm(outward, axis=1, keepdims=True)
        arc_m = np.hypot(a * np.sin(phi), b * np.cos(phi)) * (2 * math.pi / sectors)
        k, m = np.repeat(np.arange(sectors), bands), np.tile(np.arange(bands), sectors)
        centres = np.concatenate([np.column_stack([rim[k], z[m]]), [[0.0, 0.0, height_m]]])
        normals = np.concatenate([np.column_stack([outward[k], np.zeros(len(k))]), [[0.0, 0.0, 1.0]]])
        areas = np.concatenate([arc_m[k] * (height_m / bands), [math.pi * a * b]])
        return cls(Patches(centres_m=centres, normals=normals, areas_m2=areas), sectors, bands)

    def in_world(self, pose: ActorPose) -> Patches:
        """The patches placed at the actor's ground pose (world frame)."""
        c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
        world_from_actor = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        origin = np.array([pose.x_m, pose.y_m, pose.ground_z_m])
        p = self.patches
        return Patches(centres_m=p.centres_m @ world_from_actor.T + origin, normals=p.normals @ world_from_actor.T, areas_m2=p.areas_m2)


def view_worth(
    patches: Patches,
    world_from_camera: np.ndarray,
    intrinsics: np.ndarray,
    box_px: tuple[float, float, float, float],
    *,
    reference_m: float,
) -> np.ndarray:
    """(N,) what one view is worth to each world-frame patch, relative to a frontal view from ``reference_m``.

    ``box_px`` (col_min, row_min, col_max, row_max) is where the actor's pixels are: a patch whose
    centre projects outside it (or behind the camera) was not seen, whatever its angle.
    """
    camera_m = world_from_camera[:3, 3]
    rays = camera_m - patches.centres_m
    distance = np.linalg.norm(rays, axis=1)
    cosine = np.einsum("ij,ij->i", rays, patches.normals) / np.maximum(distance, 1e-9)
    in_camera = (patches.centres_m - camera_m) @ world_from_camera[:3, :3]  # rows: R^T (c - p)
    depth = in_camera[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        col = intrinsics[0, 0] * in_camera[:, 0] / depth + intrinsics[0, 2]
        row = intrinsics[1, 1] * in_camera[:, 1] / depth + intrinsics[1, 2]
    col_min, row_min, col_max, row_max = box_px
    seen = (depth > 0) & (col >= col_min) & (col <= col_max) & (row >= row_min) & (row <= row_max) & (cosine > 0)
    return np.where(seen, cosine * (reference_m / np.maximum(distance, 1e-9)) ** 2, 0.0)


class CoverageMemory:
    """The seconds' worth of view each patch of the actor has had so far (``CoverageParams``), updated frame by frame."""

    def __init__(self, params: CoverageParams, *, height_m: float, reference_m: float) -> None:
        self.params = params
        self.layout = CoverageLayout.of(height_m=height_m, sectors=params.sectors, bands=params.bands)
        self.reference_m = reference_m
        self.observed_s = np.zeros(len(self.layout.patches))
        self._last_ns: int | None = None

    def observe(
        self,
        stamp_ns: int,
        pose: ActorPose,
        world_from_camera: np.ndarray,
        intrinsics: np.ndarray,
        box_px: tuple[float, float, float, float] | None,
    ) -> None:
        """Add one frame's view (no box: the actor was not detected, so nothing was seen); the frame's time
        since the previous observed frame, at most MAX_FRAME_GAP_S, is what it is worth."""
        dt_s = 0.0 if self._last_ns is None else min(max((stamp_ns - self._last_ns) / 1e9, 0.0), MAX_FRAME_GAP_S)
        self._last_ns = stamp_ns
        if box_px is None or dt_s == 0.0 or not pose.is_finite() or not np.isfinite(world_from_camera).all():
            return
        worth = view_worth(self.layout.in_world(pose), world_from_camera, intrinsics, box_px, reference_m=self.reference_m)
        self.observed_s += dt_s * worth

    @property
    def lack(self) -> np.ndarray:
        """(N,) in (0, 1]: 1 for a patch never seen, exp(-observed_s / saturation_s)."""
        return np.exp(-self.observed_s / self.params.saturation_s)

    def weighted_patches(self, pose: ActorPose) -> Patches:
        """The patches at the actor's pose, each area weighted by what it still lacks: the ppa-complete objective's patches."""
        patches = self.layout.in_world(pose)
        c = self.params.completeness
        return Patches(patches.centres_m, patches.normals, patches.areas_m2 * ((1.0 - c) + c * self.lack))

    def message(self, stamp_ns: int) -> CoverageState:
        return CoverageState(
            stamp_ns=stamp_ns, sectors=self.layout.sectors, bands=self.layout.bands, observed_s=self.observed_s.tolist(),
            lack=self.lack.tolist(), saturation_s=self.params.saturation_s, completeness=self.params.completeness,
        )  # fmt: skip
