"""Offline reconstruction of the moving actor: short windows of RGB-D frames fused by colored ICP.

The actor moves, so only a few consecutive frames (2-5, under half a second) are fused at a
time (the paper's Sec. V-B). In each window the frames' actor pixels are back-projected with the
recorded camera poses, every other frame is registered onto the window's reference (middle)
frame with multi-scale colored ICP (Park et al. 2017), and the merged cloud is voxel-downsampled.
The registration also absorbs the actor's own motion between frames, so the merged cloud shows
the actor as it was at the reference frame's time.

Registration among a window's own frames cannot see an error shared by the whole window, so two
steps fix what the rest of each frame shows: the ground seen around the actor levels the camera
(height, pitch, roll: ``ground_correction``), and the actor's apparent path over neighbouring
frames, which a walk keeps smooth, exposes each frame's horizontal error (``PathSmoother``).
The measured effect of each step is in docs/reconstruction.md.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
from pydantic import Field

from ppacap.geometry.camera import StereoDepthNoise
from ppacap.geometry.o3d import o3d_cloud, open3d
from ppacap.geometry.pointcloud import backproject_grid
from ppacap.geometry.transforms import rotation_from_rotvec
from ppacap.pipeline.stage import Params

ICP_SCALES = (16.0, 8.0, 4.0, 2.0)
"""Voxel sizes of the colored-ICP pyramid, in multiples of the output voxel (coarse to fine);
correspondences reach twice the voxel, so the first level catches misalignments up to about
30 voxels (a 2 degree pose error moves an actor 4.5 m away by 16 cm)."""
ICP_ITERATIONS = (30, 30, 30, 20)
MIN_ICP_POINTS = 50
"""A pyramid level with fewer points in either cloud (an actor far away at a coarse voxel) is skipped."""
ACTOR_DEFORMATION_M = 0.008
"""RMS of what a rigid alignment of two frames cannot undo: the actor's own change of shape (limbs
swing, folds move) and of what the camera sees of it. Fitted to the median RMSE of alignments on
exact depth (the paper preset, 2 s walk, 1 cm voxel), where it is what remains; docs/reconstruction.md."""


class DepthNoise(str, Enum):
    """The depth sensor's noise, which the registration's acceptance limits allow for."""

    D435 = "d435"
    """Intel RealSense D435 active stereo (the d435 camera presets; ppacap.geometry.camera.StereoDepthNoise)."""
    NONE = "none"
    """Exact depth (the paper preset's simulator)."""

    def model(self) -> StereoDepthNoise | None:
        return StereoDepthNoise() if self is DepthNoise.D435 else None


class Rejection(str, Enum):
    """Why an alignment was not trusted."""

    LOW_FITNESS = "low fitness"
    HIGH_RMSE = "high RMSE"


class Registration(str, Enum):
    COLORED_ICP = "colored-icp"
    """Multi-scale colored ICP from the recorded poses."""
    NONE = "none"
    """The recorded poses as they are (concatenation, as the paper's released code does)."""


class GroundAlignment(str, Enum):
    PLANE = "plane"
    """Refine each camera's height, pitch and roll so the ground it sees lies on z = 0."""
    NONE = "none"
    """Keep the recorded camera poses' height, pitch and roll."""


class ReconstructParams(Params):
    """Parameters of the reconstruct stage."""

    window: int = Field(3, ge=1, le=15, description="Frames fused per window")
    stride: int = Field(3, ge=1, le=100, description="Frames from one window's start to the next's")
    voxel_m: float = Field(0.01, gt=0.0, le=0.2, description="Voxel size of the merged cloud; ICP runs at 16x, 8x, 4x and 2x it")
    depth_filter_px: int = Field(5, ge=1, le=31, description="Average the actor's depth over this many pixels square (1: raw depth)")
    mixed_pixel_sigmas: float = Field(
        3.0,
        ge=0.0,
        description="Drop actor pixels that no more than half their neighbours agree with to this many depth-noise sigmas, "
        "and average each pixel's depth on its own surface (0: off, the plain average)",
    )
    registration: Registration = Field(Registration.COLORED_ICP, description="colored-icp or none (the recorded poses)")
    ground: GroundAlignment = Field(
        GroundAlignment.PLANE,
        description="plane: align the ground seen around the actor with z = 0 (docs/conventions.md) before registering; none: don't",
    )
    path_frames: int = Field(
        7, ge=0, le=60, description="Re-anchor each frame on the actor's apparent path smoothed over this many frames either side (0: off)"
    )
    depth_noise: DepthNoise = Field(
        DepthNoise.D435,
        description="Depth noise the alignment limits and the mixed-pixel filter allow for: d435 (active stereo, sigma ~ z^2) "
        "or none (exact depth)",
    )
    min_fitness_ratio: float = Field(
        0.7, gt=0.0, le=1.0, description="Reject an alignment matching fewer of its points than this part of what a correct one matches"
    )
    max_rmse_ratio: float = Field(
        1.5, ge=1.0, description="Reject an alignment whose inlier RMSE exceeds this multiple of a correct one's (from voxel and noise)"
    )
    min_points: int = Field(200, ge=1, description="Skip a window with fewer actor points than this in any frame")
    max_depth_m: float = Field(10.0, gt=0.0, description="Ignore depth readings beyond this range")
    box_depth_tolerance_m: float = Field(
        0.5, gt=0.0, description="Without a mask: keep box pixels this close to the depth at the box's centre"
    )
    pose_noise_m: float = Field(0.0, ge=0.0, description="Evaluation aid: perturb each recorded camera position by this std. dev.")
    pose_noise_deg: float = Field(0.0, ge=0.0, description="Evaluation aid: perturb each recorded camera orientation by this std. dev.")
    seed: int = Field(0, ge=0, description="Seed of the pose perturbation")


@dataclass
class FrameCloud:
    """One frame's actor points, world frame (by the recorded, possibly perturbed, camera pose)."""

    stamp_ns: int
    points_m: np.ndarray
    """(N, 3) float64."""
    colors: np.ndarray
    """(N, 3) float64 in [0, 1]."""
    world_from_camera: np.ndarray
    noise_m: float = 0.0
    """RMS depth error of its points at the actor's range, after the depth filter (0: exact depth)."""
    actor_pixels: int = 0
    """Actor pixels with a depth reading in range, before the mixed-pixel filter."""
    mixed_pixels: int = 0
    """Of them, those the mixed-pixel filter dropped (``same_surface_depth``)."""


@dataclass
class Alignment:
    """The registration of one frame onto the window's reference frame."""

    stamp_ns: int
    correction: np.ndarray
    """4x4, applied in the world frame: world_from_camera refined = correction @ recorded."""
    fitness: float
    rmse_m: float
    accepted: bool
    reason: str = ""
    rejection: Rejection | None = None


@dataclass
class WindowCloud:
    """A fused window: the merged cloud at the reference frame's time, and how it was made."""

    stamp_ns: int
    frame_stamps_ns: list[int]
    points_m: np.ndarray
    colors: np.ndarray
    world_from_cameras: list[np.ndarray]
    alignments: list[Alignment]

    @property
    def fallback(self) -> bool:
        return any(not a.accepted for a in self.alignments)


def segment_box(depth_m: np.ndarray, box: tuple[int, int, int, int], *, tolerance_m: float) -> np.ndarray:
    """The actor's mask from a detection box: the box pixels at the actor's depth.

    The actor's depth is the median reading of the box's central part (half its width, the
    middle 60 % of its height: the torso), which background showing through the box's corners
    cannot move; pixels within ``tolerance_m`` of it are kept. ``box`` is (col_min, row_min,
    col_max, row_max), end-exclusive, in pixels.
    """
    mask = np.zeros(depth_m.shape, dtype=bool)
    c0, r0, c1, r1 = box
    inside = depth_m[r0:r1, c0:c1]
    valid = np.isfinite(inside) & (inside > 0)
    h, w = inside.shape
    core = inside[int(0.2 * h) : max(int(0.8 * h), int(0.2 * h) + 1), int(0.25 * w) : max(int(0.75 * w), int(0.25 * w) + 1)]
    core = core[np.isfinite(core) & (core > 0)]
    if len(core) == 0:
        return mask
    mask[r0:r1, c0:c1] = valid & (np.abs(np.where(valid, inside, 0.0) - np.median(core)) <= tolerance_m)
    return mask


def smooth_masked_depth(depth_m: np.ndarray, mask: np.ndarray, size_px: int) -> np.ndarray:
    """Depth averaged over a size x size window of the valid pixels of the mask only (0 elsewhere).

    Stereo depth noise grows with the square of the range (about 7 cm RMS at 4.5 m for a D435
    at 640x480); averaging 5 x 5 actor pixels cuts it about fivefold, and restricting the
    average to the mask keeps the background from bleeding into the actor's silhouette.
    """
    import cv2

    weight = (mask & np.isfinite(depth_m) & (depth_m > 0)).astype(np.float32)
    if size_px <= 1:
        return np.where(weight > 0, depth_m, 0.0).astype(np.float32)
    depth = np.where(weight > 0, depth_m, 0.0).astype(np.float32)
    total = cv2.boxFilter(depth, -1, (size_px, size_px), normalize=False, borderType=cv2.BORDER_CONSTANT)
    count = cv2.boxFilter(weight, -1, (size_px, size_px), normalize=False, borderType=cv2.BORDER_CONSTANT)
    return np.where(weight > 0, total / np.maximum(count, 1.0), 0.0)


MIXED_PIXEL_SIGMA_FLOOR = 0.005
"""The depth noise the mixed-pixel filter assumes at least, as a fraction of the depth: 0.5 %, the
D435 model's at 1.45 m (640x480), where the model itself gives less, or for a camera without a
noise model (``DepthNoise.NONE``); 3 sigmas of it is a 6 cm step at 4 m."""


def same_surface_depth(
    depth_m: np.ndarray, mask: np.ndarray, *, size_px: int, sigmas: float, noise: StereoDepthNoise | None, focal_px: float
) -> tuple[np.ndarray, np.ndarray]:
    """The actor's depth averaged over size x size actor pixels of its own surface, and the mixed
    pixels it leaves out: those off the surface their neighbourhood shows.

    ``depth_m`` (H, W) is the optical z of each pixel in the camera frame, in metres (0 or NaN:
    no reading); ``mask`` (H, W) bool the actor's pixels. Around each pixel, the median of the
    actor readings in a size x size window (3 x 3 at least) is the depth of the surface there; the
    tolerance is ``sigmas`` times the depth noise at that depth (``noise.sigma_m``, at least
    ``MIXED_PIXEL_SIGMA_FLOOR`` of it). A pixel is dropped unless more than half of its window's
    readings lie within the tolerance of its own: a mixed reading between two surfaces (a real
    sensor's flying pixels along a depth step, even a whole line of them, which can hold the
    median), a reading of the background through the mask's margin, or a pixel on the far side
    of a step where its window mostly shows the near one. A kept pixel (its median then lies
    within the tolerance of it) averages only the readings within the tolerance of the median, so
    an average never reaches across a step between a limb and the body behind it (the plain box
    average puts points in the gap between the legs, in straight lines along the camera's rays).
    Only the per-pixel tolerance comes from the noise model, so the filter holds for noise
    correlated between neighbours as for independent noise. Returns the (H, W) float32 depth (0 where dropped or outside the mask) and
    the (H, W) bool dropped pixels.
    """
    valid = mask & np.isfinite(depth_m) & (depth_m > 0)
    out = np.zeros(depth_m.shape, dtype=np.float32)
    dropped = np.zeros(depth_m.shape, dtype=bool)
    if not valid.any():
        return out, dropped
    window = max(size_px, 3)
    before, after = window // 2, window - 1 - window // 2  # as cv2's box filter anchors an even window
    padded = np.pad(np.where(valid, depth_m, np.inf).astype(np.float32), ((before, after), (before, after)), constant_values=np.inf)
    rows, cols = np.nonzero(valid)
    own = padded[rows + before, cols + before]
    windows = np.lib.stride_tricks.sliding_window_view(padded, (window, window))[rows, cols]
    values = np.sort(windows.reshape(len(rows), -1), axis=-1)  # (N, window^2), no reading (inf) last
    count = np.isfinite(values).sum(axis=-1)
    median = values[np.arange(len(rows)), (count - 1) // 2]
    sigma = np.maximum(noise.sigma_m(median, focal_px) if noise is not None else 0.0, np.float32(MIXED_PIXEL_SIGMA_FLOOR) * median)
    tolerance = (np.float32(sigmas) * sigma)[:, None]
    keep = 2 * (np.abs(values - own[:, None]) <= tolerance).sum(axis=-1) > count
    depth = own
    if size_px > 1:
        near = np.abs(values - median[:, None]) <= tolerance
        depth = np.where(near, values, 0.0).sum(axis=-1) / np.maximum(near.sum(axis=-1), 1)
    out[rows[keep], cols[keep]] = depth[keep]
    dropped[rows[~keep], cols[~keep]] = True
    return out, dropped


def frame_cloud(
    stamp_ns: int,
    depth_m: np.ndarray,
    color_rgb: np.ndarray,
    mask: np.ndarray,
    intrinsics: np.ndarray,
    world_from_camera: np.ndarray,
    *,
    max_depth_m: float,
    depth_filter_px: int = 1,
    mixed_pixel_sigmas: float = 0.0,
    noise: StereoDepthNoise | None = None,
) -> FrameCloud:
    """The actor's colored points of one frame, back-projected with the given camera pose, and
    their depth noise (``noise`` at the median actor depth, times what the filter's average of
    that many pixels squared leaves of it, ``StereoDepthNoise.box_average_factor``). With
    ``mixed_pixel_sigmas`` > 0 the depth is averaged on each pixel's own surface and mixed pixels
    are dropped (``same_surface_depth``); 0 keeps the plain average over the mask (``smooth_masked_depth``)."""
    in_range = np.where(np.isfinite(depth_m) & (depth_m <= max_depth_m), depth_m, 0.0)
    if mixed_pixel_sigmas > 0:
        focal_px = float(intrinsics[0, 0])
        depth, dropped = same_surface_depth(
            in_range, mask, size_px=depth_filter_px, sigmas=mixed_pixel_sigmas, noise=noise, focal_px=focal_px
        )
    else:
        depth, dropped = smooth_masked_depth(in_range, mask, depth_filter_px), np.zeros(mask.shape, dtype=bool)
    points, valid = backproject_grid(depth, intrinsics, world_from_camera)
    keep = valid & mask
    noise_m = 0.0
    if noise is not None and keep.any():
        noise_m = float(noise.sigma_m(np.median(depth[keep]), float(intrinsics[0, 0]))) * noise.box_average_factor(depth_filter_px)
    colors = color_rgb[keep].astype(np.float64) / 255.0
    return FrameCloud(stamp_ns, points[keep], colors, world_from_camera, noise_m, int((keep | dropped).sum()), int(dropped.sum()))


GROUND_BANDS_M = (0.3, 0.15, 0.08, 0.05)
"""Successive inlier bands of the ground fit: around z = 0 by the recorded pose, then around the
plane fitted so far."""
GROUND_MAX_RANGE_M = 8.0
_GROUND_STRIDE = 4


def ground_correction(
    depth_m: np.ndarray, actor_mask: np.ndarray, intrinsics: np.ndarray, world_from_camera: np.ndarray
) -> np.ndarray | None:
    """The world-frame correction (4x4) that puts the ground seen by a camera onto z = 0.

    Fits a plane to the non-actor pixels within 8 m, weighting each by 1/z^4 (stereo depth
    noise grows as z^2) and narrowing the inlier band around the fit at each round; returns
    the rotation about the camera centre that levels the plane, followed by the vertical shift
    onto z = 0. The camera's pitch, roll and height are observable from the ground, its yaw
    and horizontal position are not. None when fewer than 200 ground pixels are seen.
    """
    step = _GROUND_STRIDE
    depth = np.nan_to_num(depth_m)[::step, ::step]
    depth = np.where(actor_mask[::step, ::step] | (depth > GROUND_MAX_RANGE_M), 0.0, depth)
    points, valid = backproject_grid(depth, intrinsics, world_from_camera, stride=step)
    points, weights = points[valid], 1.0 / depth[valid] ** 4
    centre, normal = np.zeros(3), np.array([0.0, 0.0, 1.0])
    for band in GROUND_BANDS_M:
        inliers = np.abs((points - centre) @ normal) < band
        if inliers.sum() < 200:
            return None
        chosen, w = points[inliers], weights[inliers]
        centre = (w[:, None] * chosen).sum(0) / w.sum()
        normal = np.linalg.svd((chosen - centre) * np.sqrt(w)[:, None], full_matrices=False)[2][2]
        normal = normal if normal[2] > 0 else -normal
    axis = np.cross(normal, [0.0, 0.0, 1.0])
    sin = float(np.linalg.norm(axis))
    rotation = rotation_from_rotvec(axis / sin * math.atan2(sin, normal[2])) if sin > 1e-12 else np.eye(3)
    eye = world_from_camera[:3, 3]
    correction = np.eye(4)
    correction[:3, :3] = rotation
    correction[:3, 3] = eye - rotation @ eye
    correction[2, 3] -= (rotation @ centre + correction[:3, 3])[2]
    return correction


def perturb_pose(world_from_camera: np.ndarray, rng: np.random.Generator, *, sigma_m: float, sigma_rad: float) -> np.ndarray:
    """The pose with a random rotation about the camera centre and a random shift (evaluation aid)."""
    rotation = rotation_from_rotvec(rng.normal(scale=sigma_rad, size=3))
    out = world_from_camera.copy()
    out[:3, :3] = world_from_camera[:3, :3] @ rotation
    out[:3, 3] = world_from_camera[:3, 3] + rng.normal(scale=sigma_m, size=3)
    return out


def expected_alignment(voxel_m: float, noise_m: float) -> tuple[float, float]:
    """(fitness, inlier RMSE) of a correct alignment at an ICP level of voxel ``voxel_m`` between
    two clouds whose points' depth noise together is ``noise_m`` (RMS).

    A point's distance to its nearest neighbour in the other cloud is modelled as |N(0, e^2)|,
    e^2 = voxel^2 / pi (the in-plane distance to the nearest of points scattered one a voxel, as
    voxel centroids of a surface are: that of a Poisson process) + noise^2 + ACTOR_DEFORMATION_M^2; ICP counts the pairs within its reach of 2 voxels. So
    fitness = P(|d| < reach), and the RMSE is that of the normal truncated at the reach.
    Measured in docs/reconstruction.md.
    """
    spread = math.sqrt(voxel_m**2 / math.pi + noise_m**2 + ACTOR_DEFORMATION_M**2)
    x = 2 * voxel_m / spread
    fitness = math.erf(x / math.sqrt(2))
    density = math.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)
    return fitness, spread * math.sqrt(max(1 - 2 * x * density / fitness, 0.0))


def rejection(fitness: float, rmse_m: float, *, voxel_m: float, noise_m: float, params: ReconstructParams) -> Rejection | None:
    """Why an alignment is not trusted (None: it is): it matched too few points, or too loosely,
    against what a correct one at its voxel and depth noise does (``expected_alignment``)."""
    expected_fitness, expected_rmse_m = expected_alignment(voxel_m, noise_m)
    if fitness < params.min_fitness_ratio * expected_fitness:
        return Rejection.LOW_FITNESS
    if rmse_m > params.max_rmse_ratio * expected_rmse_m:
        return Rejection.HIGH_RMSE
    return None


class _Pyramid:
    """A frame's cloud as ICP reads it: voxel-downsampled at each level, with normals, each level
    made on first use and kept, so a frame aligned twice (a path link's source, then the next
    link's target; a window's reference) is prepared once."""

    def __init__(self, cloud: FrameCloud, voxel_m: float) -> None:
        self.cloud, self._voxel_m = cloud, voxel_m
        self._full: Any = None
        """The open3d cloud at full resolution, made on first use."""
        self._levels: dict[float, Any] = {}

    def level(self, scale: float):
        """The open3d cloud at ``scale`` times the voxel, with normals when it has MIN_ICP_POINTS."""
        if scale not in self._levels:
            o3d = open3d()
            if self._full is None:
                self._full = o3d_cloud(self.cloud.points_m, self.cloud.colors)
            voxel = self._voxel_m * scale
            down = self._full.voxel_down_sample(voxel)
            if len(down.points) >= MIN_ICP_POINTS:
                down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=2 * voxel, max_nn=30))
            self._levels[scale] = down
        return self._levels[scale]


def _align(source: _Pyramid, target: _Pyramid, params: ReconstructParams) -> tuple[np.ndarray, float, float, float]:
    """Multi-scale colored ICP of source onto target (world frame): correction, fitness, RMSE and
    the voxel of the finest level run (levels too coarse for the clouds are skipped)."""
    o3d = open3d()
    registration = o3d.pipelines.registration
    correction = np.eye(4)
    fitness = rmse = 0.0
    finest = params.voxel_m * ICP_SCALES[-1]
    for scale, iterations in zip(ICP_SCALES, ICP_ITERATIONS, strict=True):
        voxel = params.voxel_m * scale
        src, tgt = source.level(scale), target.level(scale)
        if len(src.points) < MIN_ICP_POINTS or len(tgt.points) < MIN_ICP_POINTS:
            continue
        try:
            result = registration.registration_colored_icp(
                src, tgt, 2 * voxel, correction,
                registration.TransformationEstimationForColoredICP(),
                registration.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=iterations),
            )  # fmt: skip
        except RuntimeError:  # open3d raises when no point pair is within reach
            return np.eye(4), 0.0, 0.0, voxel
        correction, fitness, rmse, finest = np.asarray(result.transformation), float(result.fitness), float(result.inlier_rmse), voxel
    return correction, fitness, rmse, finest


def mean_transform(transforms: list[np.ndarray]) -> np.ndarray:
    """The average of 4x4 rigid transforms: mean translation, rotation projected back onto SO(3)."""
    mean = np.mean(transforms, axis=0)
    u, _, vt = np.linalg.svd(mean[:3, :3])
    rotation = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, mean[:3, 3]
    return out


def _shifted(cloud: FrameCloud, shift_m: np.ndarray) -> FrameCloud:
    pose = cloud.world_from_camera.copy()
    pose[:3, 3] += shift_m
    return dataclasses.replace(cloud, points_m=cloud.points_m + shift_m, world_from_camera=pose)


class PathSmoother:
    """Re-anchors frames on the actor's smoothed apparent path; releases each frame K frames late.

    Colored ICP of each frame onto the previous one measures how the actor's cloud moved: the
    actor's own (smooth) walk plus the difference of the two frames' pose errors. Chaining the
    moves gives the actor's apparent horizontal path; a straight-line fit over the K frames on
    either side of a frame follows the walk, and the frame's deviation from it is its pose error,
    which is removed. Height is the ground alignment's business, so only x and y are touched.
    A failed link (or a frame without actor points) starts a new, separately smoothed segment.
    """

    def __init__(self, params: ReconstructParams) -> None:
        self.params = params
        self._pending: list[tuple[int, FrameCloud | None]] = []
        self._path: dict[int, tuple[int, float, np.ndarray]] = {}
        """frame index -> (segment, time s, apparent xy)."""
        self._count = 0
        self._segment = 0
        self._previous: FrameCloud | None = None
        self._previous_pyramid: _Pyramid | None = None
        """The last linked frame's pyramid: the next link's target."""

    def push(self, cloud: FrameCloud | None) -> list[FrameCloud | None]:
        """Add the next frame (None: no actor points); return the frames now final, in order."""
        index = self._count
        self._count += 1
        if cloud is not None:
            self._link(index, cloud)
        else:
            self._segment += 1
        self._previous = cloud
        self._pending.append((index, cloud))
        ready = [item for item in self._pending if item[0] <= index - self.params.path_frames]
        self._pending = self._pending[len(ready) :]
        return [self._correct(i, c) for i, c in ready]

    def flush(self) -> list[FrameCloud | None]:
        ready, self._pending = self._pending, []
        return [self._correct(i, c) for i, c in ready]

    def _link(self, index: int, cloud: FrameCloud) -> None:
        time_s = cloud.stamp_ns / 1e9
        source = _Pyramid(cloud, self.params.voxel_m)
        target, self._previous_pyramid = self._previous_pyramid, source
        previous = self._path.get(index - 1)
        if self.params.path_frames == 0 or previous is None or self._previous is None:
            self._segment += previous is None
            self._path[index] = (self._segment, time_s, np.zeros(2))
            return
        if target is None or target.cloud is not self._previous:
            target = _Pyramid(self._previous, self.params.voxel_m)
        correction, fitness, rmse, voxel = _align(source, target, self.params)
        noise_m = math.hypot(cloud.noise_m, self._previous.noise_m)
        if rejection(fitness, rmse, voxel_m=voxel, noise_m=noise_m, params=self.params) is not None:
            self._segment += 1
            self._path[index] = (self._segment, time_s, np.zeros(2))
            return
        centre = cloud.points_m.mean(axis=0)
        moved = correction[:3, :3] @ centre + correction[:3, 3] - centre
        self._path[index] = (self._segment, time_s, previous[2] - moved[:2])
        self._path.pop(index - 2 * self.params.path_frames - 2, None)

    def _correct(self, index: int, cloud: FrameCloud | None) -> FrameCloud | None:
        if cloud is None or self.params.path_frames == 0:
            return cloud
        segment, time_s, apparent = self._path[index]
        k = self.params.path_frames
        near = [self._path[j] for j in range(index - k, index + k + 1) if j in self._path and self._path[j][0] == segment]
        if len(near) < 3:
            return cloud
        times = np.array([n[1] for n in near]) - time_s
        xy = np.array([n[2] for n in near])
        design = np.stack([np.ones_like(times), times], axis=1)
        coefficients, *_ = np.linalg.lstsq(design, xy, rcond=None)
        deviation = apparent - coefficients[0]  # the fitted line at this frame's time
        return _shifted(cloud, -np.array([deviation[0], deviation[1], 0.0]))


def fuse_window(frames: list[FrameCloud], params: ReconstructParams) -> WindowCloud:
    """Register every frame onto the middle one, re-anchor, merge and voxel-downsample.

    Registration makes the frames agree with the reference frame, errors of its pose included.
    The window is then moved by the inverse of the mean correction (the reference's, and a
    rejected frame's, counting as the identity): with independent pose errors the fused cloud's
    error becomes their mean instead of the reference frame's own, and with exact poses the
    mean correction is the actor's mean motion relative to the middle frame, near zero for a
    steady walk. A rejected frame moves with the reference, keeping its recorded pose relative
    to it.
    """
    reference = len(frames) // 2
    target = _Pyramid(frames[reference], params.voxel_m)
    alignments = []
    for index, frame in enumerate(frames):
        alignment = Alignment(frame.stamp_ns, np.eye(4), 1.0, 0.0, True)
        if index != reference and params.registration is Registration.COLORED_ICP:
            correction, fitness, rmse, voxel = _align(_Pyramid(frame, params.voxel_m), target, params)
            alignment = Alignment(frame.stamp_ns, correction, fitness, rmse, True)
            noise_m = math.hypot(frame.noise_m, frames[reference].noise_m)
            alignment.rejection = rejection(fitness, rmse, voxel_m=voxel, noise_m=noise_m, params=params)
            if alignment.rejection is not None:
                expected_fitness, expected_rmse_m = expected_alignment(voxel, noise_m)
                alignment.accepted = False
                alignment.correction = np.eye(4)
                found = (
                    "no point pairs within reach"
                    if fitness == 0
                    else f"fitness {fitness:.2f} (a correct one {expected_fitness:.2f}), "
                    f"RMSE {rmse * 1000:.1f} mm (a correct one {expected_rmse_m * 1000:.1f} mm)"
                )
                alignment.reason = f"{found}: kept the recorded pose"
        alignments.append(alignment)
    anchor = np.linalg.inv(mean_transform([a.correction for a in alignments]))
    merged = o3d_cloud(np.zeros((0, 3)), np.zeros((0, 3)))
    poses = []
    for frame, alignment in zip(frames, alignments, strict=True):
        world_from_aligned = anchor @ alignment.correction
        cloud = o3d_cloud(frame.points_m, frame.colors)
        cloud.transform(world_from_aligned)
        merged += cloud
        poses.append(world_from_aligned @ frame.world_from_camera)
    merged = merged.voxel_down_sample(params.voxel_m)
    return WindowCloud(
        stamp_ns=frames[reference].stamp_ns,
        frame_stamps_ns=[f.stamp_ns for f in frames],
        points_m=np.asarray(merged.points),
        colors=np.asarray(merged.colors),
        world_from_cameras=poses,
        alignments=[a for i, a in enumerate(alignments) if i != reference],
    )
