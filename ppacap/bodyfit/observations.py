"""What the body fit sees of each recorded frame: the actor's depth points, its silhouette, the
detector's 2D keypoints and the tracker's position and heading. Never the simulation's truth."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass

import numpy as np

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.errors import PpacapError
from ppacap.geometry.camera import intrinsics
from ppacap.messages.foxglove import CameraCalibration
from ppacap.messages.images import decode_depth
from ppacap.messages.ppacap import COCO_KEYPOINTS, ActorTrack, Detection
from ppacap.pipeline.frames import Frame, FrameGrouper, world_from_camera
from ppacap.pipeline.stage import Envelope
from ppacap.progress import ProgressCallback, report_progress
from ppacap.reconstruction.actor_pixels import actor_mask
from ppacap.reconstruction.fusion import GroundAlignment, ReconstructParams, frame_cloud, ground_correction, perturb_pose

FIT_TOPICS = (topics.DEPTH, topics.MASK, topics.CALIBRATION, topics.TF, topics.DETECTION, topics.ACTOR_TRACK)
"""What the fit reads of a recording (no color: the fit is geometric)."""


@dataclass
class FitFrame:
    """One frame's observations of the actor, world frame."""

    stamp_ns: int
    points_m: np.ndarray
    """(N, 3) actor depth points (at most ``max_points``, a seeded sample)."""
    outside_px: np.ndarray
    """(H / s, W / s) float32: each pixel's signed distance (in full-resolution pixels) to the
    edge of the actor's silhouette, positive outside (s: ``silhouette_scale``; ``outside_distance``)."""
    silhouette_scale: int
    intrinsics: np.ndarray
    world_from_camera: np.ndarray
    keypoints_px: np.ndarray
    """(17, 2) COCO keypoints (column, row), pixel centres at integer + 0.5."""
    keypoint_weights: np.ndarray
    """(17,) the detector's score where visible, else 0."""
    track_xy_m: np.ndarray
    """(2,) the tracker's actor position."""
    track_yaw_rad: float


@dataclass(frozen=True)
class ObservationSettings:
    """How frames become FitFrames: the fit's own sampling, the rest as the reconstruct stage sees frames."""

    max_points: int
    silhouette_scale: int
    reconstruct: ReconstructParams
    """Depth filter, mixed-pixel filter, ground alignment, pose perturbation and seed, as in the windows."""


class Observer:
    """Turns recorded frames into FitFrames; counts what it could not use."""

    def __init__(self, settings: ObservationSettings) -> None:
        self.settings = settings
        self._rng = np.random.default_rng(settings.reconstruct.seed + 1)
        self._noise = np.random.default_rng(settings.reconstruct.seed)
        self.warnings: list[str] = []
        self.skipped: dict[str, int] = {}

    def _skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1

    def observe(self, frame: Frame) -> FitFrame | None:
        """The frame's FitFrame, from its depth (standalone fits; the reconstruct stage calls ``fit_frame``)."""
        r = self.settings.reconstruct
        depth = frame.depth()
        if depth is None:
            return None
        calibration = frame.get(topics.CALIBRATION, CameraCalibration)
        camera_pose = world_from_camera(frame)
        if calibration is None or camera_pose is None:
            self._skip("a calibration or camera pose")
            return None
        try:
            depth_m = decode_depth(depth)
            mask = actor_mask(frame, depth_m, box_depth_tolerance_m=r.box_depth_tolerance_m)
        except PpacapError as exc:
            self.warnings.append(f"frame at {frame.stamp_ns / 1e9:.3f} s skipped: {exc}")
            return None
        if mask is None or mask.shape != depth_m.shape or not mask.any():
            self._skip("actor pixels")
            return None
        k = intrinsics(calibration)
        if r.pose_noise_m > 0 or r.pose_noise_deg > 0:
            camera_pose = perturb_pose(camera_pose, self._noise, sigma_m=r.pose_noise_m, sigma_rad=math.radians(r.pose_noise_deg))
        if r.ground is GroundAlignment.PLANE:
            correction = ground_correction(depth_m, mask, k, camera_pose)
            if correction is not None:
                camera_pose = correction @ camera_pose
        no_color = np.zeros((*depth_m.shape, 3), dtype=np.uint8)
        cloud = frame_cloud(
            frame.stamp_ns, depth_m, no_color, mask, k, camera_pose, max_depth_m=r.max_depth_m, depth_filter_px=r.depth_filter_px,
            mixed_pixel_sigmas=r.mixed_pixel_sigmas, noise=r.depth_noise.model(),
        )  # fmt: skip
        return self.fit_frame(frame, cloud.points_m, mask, k, camera_pose)

    def fit_frame(
        self, frame: Frame, points_m: np.ndarray, mask: np.ndarray, k: np.ndarray, world_from_camera_: np.ndarray
    ) -> FitFrame | None:
        """The FitFrame of a frame whose actor points (world, by ``world_from_camera_``) and mask are known; None without a track."""
        track = frame.get(topics.ACTOR_TRACK, ActorTrack)
        if track is None or not {"x_m", "y_m", "yaw_rad"} <= set(track.state_names):
            self._skip(f"a {topics.ACTOR_TRACK} position and heading")
            return None
        s = self.settings
        points = points_m
        if len(points) > s.max_points:
            points = points[np.sort(self._rng.choice(len(points), s.max_points, replace=False))]
        detection = frame.get(topics.DETECTION, Detection)
        keypoints, weights = np.zeros((17, 2)), np.zeros(17)
        if detection is not None and len(detection.keypoints) == len(COCO_KEYPOINTS):
            keypoints = np.array([[p.x_px, p.y_px] for p in detection.keypoints])
            weights = np.array([p.score if p.visible else 0.0 for p in detection.keypoints])
        state = dict(zip(track.state_names, track.state, strict=True))
        return FitFrame(
            stamp_ns=frame.stamp_ns,
            points_m=points,
            outside_px=outside_distance(mask, s.silhouette_scale),
            silhouette_scale=s.silhouette_scale,
            intrinsics=k,
            world_from_camera=world_from_camera_,
            keypoints_px=keypoints,
            keypoint_weights=weights,
            track_xy_m=np.array([state["x_m"], state["y_m"]]),
            track_yaw_rad=float(state["yaw_rad"]),
        )


def outside_distance(mask: np.ndarray, scale: int) -> np.ndarray:
    """Signed distance (full-resolution pixels) of every pixel to the mask's edge, at 1/scale
    resolution: positive outside, negative inside.

    The edge lies half a pixel from the centres either side of it, so sampling this image
    bilinearly gives 0 on the edge itself; a plain distance to the mask (0 inside) would read half
    a pixel at the edge and pull a fitted silhouette inwards by that much on every side.
    """
    import cv2  # here, not at the top: `ppacap --help` loads this module's parameters, not OpenCV

    small = cv2.resize(mask.astype(np.uint8), (mask.shape[1] // scale, mask.shape[0] // scale), interpolation=cv2.INTER_AREA) >= 1
    outside = cv2.distanceTransform((~small).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    inside = cv2.distanceTransform(small.astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return (np.where(small, 0.5 - inside, outside - 0.5) * scale).astype(np.float32)


EDGE_POINTS = 128
"""Points on the silhouette's edge per frame that the fit's outline reaches for."""
EDGE_BORDER_PX = 4.0
"""Edge points this near the image's border are left out: there the frame, not the actor, cuts the mask."""


def silhouette_edge(outside_px: np.ndarray, scale: int, *, most: int = EDGE_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Points (K, 2) on the silhouette's edge (column, row; full-resolution pixels) and the edge's
    outward unit normals (K, 2) there, from ``outside_distance``'s image: at most ``most``, spread
    evenly along the edge, each moved from its inside pixel's centre onto the edge (distance 0)."""
    import cv2

    contours, _ = cv2.findContours((outside_px < 0).astype(np.uint8), cv2.RETR_LIST, cv2.CHAIN_APPROX_NONE)
    if not contours:
        return np.zeros((0, 2)), np.zeros((0, 2))
    cols, rows = np.concatenate([c.reshape(-1, 2) for c in contours]).T
    h, w = outside_px.shape
    margin = EDGE_BORDER_PX / scale
    away = (cols >= margin) & (cols < w - margin) & (rows >= margin) & (rows < h - margin)
    cols, rows = cols[away], rows[away]
    grad_col = cv2.Sobel(outside_px, cv2.CV_32F, 1, 0, ksize=5)  # the wide stencil smooths the pixel steps
    grad_row = cv2.Sobel(outside_px, cv2.CV_32F, 0, 1, ksize=5)
    normal = np.stack([grad_col[rows, cols], grad_row[rows, cols]], 1).astype(np.float64)
    length = np.linalg.norm(normal, axis=1)
    normal = normal / np.maximum(length, 1e-9)[:, None]
    at = np.stack([cols + 0.5, rows + 0.5], 1) * scale
    for _ in range(3):  # onto the zero of the image sampled bilinearly, the edge the outside term sees
        small = (at / scale - 0.5).astype(np.float32)
        distance = cv2.remap(outside_px, small[:, 0], small[:, 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        at = at - distance.reshape(-1, 1) * normal
    keep = (length > 0) & np.all((at >= EDGE_BORDER_PX) & (at <= np.array([w, h]) * scale - EDGE_BORDER_PX), axis=1)
    at, normal = at[keep], normal[keep]
    if len(at) > most:
        chosen = np.unique(np.linspace(0, len(at) - 1, most).round().astype(int))
        at, normal = at[chosen], normal[chosen]
    return at, normal


def read_fit_frames(
    flight: str | os.PathLike[str], settings: ObservationSettings, *, on_progress: ProgressCallback | None = None
) -> tuple[list[FitFrame], Observer]:
    """Every usable frame of a recording, in time order, and the observer (its warnings and skip counts)."""
    reader = ArtifactReader(flight)
    grouper = FrameGrouper()
    observer = Observer(settings)
    frames: list[FitFrame] = []

    def take(frame: Frame | None) -> None:
        if frame is not None:
            observed = observer.observe(frame)
            if observed is not None:
                frames.append(observed)

    for raw in reader.messages(list(FIT_TOPICS)):
        take(grouper.add(Envelope.from_raw(raw)))
        report_progress(on_progress, reader.position, reader.report.size_bytes, "bytes", phase="reading")
    take(grouper.flush())
    observer.warnings = [w.text for w in grouper.skipped] + observer.warnings
    return frames, observer
