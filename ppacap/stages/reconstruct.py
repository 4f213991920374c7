"""``reconstruct``: fuse short windows of a flight's RGB-D frames into point clouds of the actor.

Each frame needs color, depth, the camera calibration and the camera pose (/tf), and the actor's
pixels: the simulation's mask, or else the detection box with the dominant depth inside it.
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import Field

from ppacap import topics
from ppacap.bodyfit.wholebody import BodyOutput, WholeBodyBuilder, WholeBodyParams
from ppacap.errors import PpacapError
from ppacap.geometry.camera import intrinsics
from ppacap.geometry.transforms import pose_from_transform
from ppacap.messages.foxglove import CameraCalibration, CompressedImage, PointCloud, PosesInFrame, SceneUpdate, Time
from ppacap.messages.images import decode_color, decode_depth
from ppacap.messages.pointcloud import cloud_message
from ppacap.messages.ppacap import BodyModel, ReconWindow
from ppacap.pipeline.frames import Frame, FrameProcessor, Framewise, world_from_camera
from ppacap.pipeline.stage import Envelope, Stage, StageWarning
from ppacap.progress import Progress, ProgressCallback
from ppacap.reconstruction.actor_pixels import actor_mask
from ppacap.reconstruction.fusion import (
    FrameCloud,
    GroundAlignment,
    PathSmoother,
    ReconstructParams,
    Registration,
    frame_cloud,
    fuse_window,
    ground_correction,
    perturb_pose,
)


class ReconstructStageParams(ReconstructParams):
    """Parameters of the reconstruct stage: the windows' and the whole-body model's."""

    body: WholeBodyParams = Field(default_factory=WholeBodyParams, description="The whole-body model of the flight")


class ReconstructProcessor(FrameProcessor):
    def __init__(self, params: ReconstructParams, *, body: WholeBodyParams | None = None) -> None:
        """Windows by ``params``; also the whole-body model when ``body`` asks for it."""
        self.params = params
        self._body = WholeBodyBuilder(body, params) if body is not None and body.model is BodyOutput.FUSED else None
        self._window_stamps_ns: list[int] = []
        self.finish_progress: ProgressCallback | None = None
        """Where the whole-body model's fit reports its iterations (the runner sets it)."""
        self.warnings: list[StageWarning] = []
        self._noise = params.depth_noise.model()
        self._path = PathSmoother(
            params if params.registration is Registration.COLORED_ICP else params.model_copy(update={"path_frames": 0})
        )
        self._window: list[FrameCloud | None] = []
        self._skip = 0
        self._rng = np.random.default_rng(params.seed)
        self._frames_with_images = 0
        self._segmented = 0
        self._windows = 0

    @property
    def counts(self) -> dict[str, int]:
        return {"windows": self._windows}

    def _skip_frame(self, frame: Frame, problem: str, cause: str) -> None:
        self.warnings.append(StageWarning(f"frame at {frame.stamp_ns / 1e9:.3f} s skipped: {problem}", "frames", "skipped", cause))

    def progress(self, frames_done: int, frames_expected: int | None) -> Progress:
        """Windows made (fused or skipped) of those the expected frames make."""
        if frames_expected is None:
            return Progress(self._windows, None, "windows")
        window, stride = self.params.window, self.params.stride
        expected = (frames_expected - window) // stride + 1 if frames_expected >= window else 0
        return Progress(self._windows, max(expected, self._windows), "windows")

    def finish_frames(self) -> list[Envelope]:
        """Flush the path smoother's last frames into windows, then build the whole-body model; refuse a
        flight without actor pixels."""
        out: list[Envelope] = []
        for cloud in self._path.flush():
            out += self._collect(cloud)
        if self._frames_with_images and not self._segmented:
            raise PpacapError(
                f"no frame has an actor mask ({topics.MASK}) or detection ({topics.DETECTION}): "
                "cannot tell the actor's pixels (run `ppacap detect` first)"
            )
        return out + self._whole_body()

    def _whole_body(self) -> list[Envelope]:
        """The whole-body model's messages (none, and a warning, when the flight cannot give one)."""
        if self._body is None:
            return []
        whole, warnings = self._body.build(on_progress=self.finish_progress)
        self.warnings += [StageWarning(text) for text in warnings]
        if whole is None:
            return []
        out = [
            Envelope.of(topics.RECON_BODY_MODEL, whole.message()),
            Envelope.of(topics.RECON_BODY_MESH, whole.mesh_scene(), stamp_ns=whole.fit.poses[0].stamp_ns),
        ]
        stamps = self._window_stamps_ns or [whole.fit.poses[0].stamp_ns]
        out += [
            Envelope.of(topics.RECON_BODY, scene, stamp_ns=stamp) for stamp, scene in zip(stamps, whole.posed_scenes(stamps), strict=True)
        ]
        return out

    def _cloud(self, frame: Frame) -> FrameCloud | None:
        """The frame's actor cloud; None when the frame lacks what it takes (nothing to fuse)."""
        depth = frame.depth()
        color = frame.get(topics.COLOR, CompressedImage)
        calibration = frame.get(topics.CALIBRATION, CameraCalibration)
        camera_pose = world_from_camera(frame)
        if depth is None or color is None or calibration is None or camera_pose is None:
            return None
        self._frames_with_images += 1
        try:
            depth_m, rgb = decode_depth(depth), decode_color(color)
        except PpacapError as exc:  # one damaged image costs its window, not the run
            self._skip_frame(frame, str(exc), "unreadable image")
            return None
        if rgb.shape[:2] != depth_m.shape:
            self._skip_frame(frame, f"color {rgb.shape[:2]} and depth {depth_m.shape} differ in size", "image sizes differ")
            return None
        try:
            mask = actor_mask(frame, depth_m, box_depth_tolerance_m=self.params.box_depth_tolerance_m)
        except PpacapError as exc:
            self._skip_frame(frame, str(exc), "unreadable image")
            return None
        if mask is None:
            return None
        if mask.shape != depth_m.shape:
            self._skip_frame(frame, f"mask {mask.shape} and depth {depth_m.shape} differ in size", "image sizes differ")
            return None
        self._segmented += 1
        k = intrinsics(calibration)
        if self.params.pose_noise_m > 0 or self.params.pose_noise_deg > 0:
            camera_pose = perturb_pose(
                camera_pose, self._rng, sigma_m=self.params.pose_noise_m, sigma_rad=math.radians(self.params.pose_noise_deg)
            )
        if self.params.ground is GroundAlignment.PLANE:
            correction = ground_correction(depth_m, mask, k, camera_pose)
            if correction is not None:
                camera_pose = correction @ camera_pose
        cloud = frame_cloud(
            frame.stamp_ns, depth_m, rgb, mask, k, camera_pose,
            max_depth_m=self.params.max_depth_m, depth_filter_px=self.params.depth_filter_px,
            mixed_pixel_sigmas=self.params.mixed_pixel_sigmas, noise=self._noise,
        )  # fmt: skip
        if self._body is not None:
            self._body.add(frame, cloud, mask, k)
        return cloud

    def on_frame(self, frame: Frame) -> list[Envelope]:
        cloud = self._cloud(frame)
        if cloud is None and frame.depth() is None:
            return []  # an instant without images (for example a lone log message)
        out: list[Envelope] = []
        for ready in self._path.push(cloud):
            out += self._collect(ready)
        return out

    def _collect(self, cloud: FrameCloud | None) -> list[Envelope]:
        if self._skip:
            self._skip -= 1
            return []
        self._window.append(cloud)
        if len(self._window) < self.params.window:
            return []
        window, self._window = self._window, []
        self._windows += 1
        keep = max(self.params.window - self.params.stride, 0)
        if keep:
            self._window = window[-keep:]
        self._skip = max(self.params.stride - self.params.window, 0)
        return self._fuse(window)

    def _fuse(self, window: list[FrameCloud | None]) -> list[Envelope]:
        params = self.params
        present = [c for c in window if c is not None]
        counts = [len(c.points_m) for c in present]
        if len(present) < len(window) or min(counts) < params.min_points:
            stamp = present[len(present) // 2].stamp_ns if present else None
            if stamp is None:
                return []
            reason = f"too few actor points ({min(counts) if counts else 0} < {params.min_points} in a frame)"
            self.warnings.append(
                StageWarning(f"window at {stamp / 1e9:.3f} s skipped: {reason}", "windows", "skipped", "too few actor points")
            )
            skipped = ReconWindow(stamp_ns=stamp, frame_stamps_ns=[c.stamp_ns for c in present], skipped=True, reason=reason)
            return [Envelope.of(topics.RECON_WINDOW, skipped)]
        fused = fuse_window(present, params)
        self._window_stamps_ns.append(fused.stamp_ns)
        rejections = [a.rejection for a in fused.alignments if a.rejection is not None]
        reasons = [f"frame at {a.stamp_ns / 1e9:.3f} s: {a.reason}" for a in fused.alignments if not a.accepted]
        if rejections:
            text = f"window at {fused.stamp_ns / 1e9:.3f} s: " + "; ".join(reasons)
            self.warnings.append(StageWarning(text, "windows", "kept a recorded pose", rejections[0].value))
        diagnostics = ReconWindow(
            stamp_ns=fused.stamp_ns,
            frame_stamps_ns=fused.frame_stamps_ns,
            points=len(fused.points_m),
            registration=params.registration.value,
            fitness=[a.fitness for a in fused.alignments],
            rmse_m=[a.rmse_m for a in fused.alignments],
            accepted=[a.accepted for a in fused.alignments],
            fallback=fused.fallback,
            reason="; ".join(reasons),
            actor_pixels=sum(c.actor_pixels for c in present),
            mixed_pixels=sum(c.mixed_pixels for c in present),
        )
        poses = PosesInFrame(
            timestamp=Time.from_ns(fused.stamp_ns), frame_id="world", poses=[pose_from_transform(p) for p in fused.world_from_cameras]
        )
        cloud = cloud_message(fused.points_m, fused.colors, stamp_ns=fused.stamp_ns)
        return [
            Envelope.of(topics.RECON_CLOUD, cloud, stamp_ns=fused.stamp_ns),
            Envelope.of(topics.RECON_POSES, poses, stamp_ns=fused.stamp_ns),
            Envelope.of(topics.RECON_WINDOW, diagnostics),
        ]


def _processor(params: ReconstructStageParams) -> ReconstructProcessor:
    return ReconstructProcessor(params, body=params.body)


RECONSTRUCT = Stage(
    name="reconstruct",
    version=11,  # 3: the depth filter leaves of correlated stereo noise what StereoDepthNoise.box_average_factor says; 4: the mixed-pixel filter; 5: the whole-body model; 6: the body fit's walking prior; 7: and its level soles; 8: the fitted body fills its silhouette (the edge term); 9: the edge term two-sided; 10: the occlusion test; 11: the root path smoothed by a local line or quadratic, by their estimated risk
    summary="Reconstruct the moving actor: fuse short windows of RGB-D frames with multi-scale colored ICP, and fit and fuse one whole-body model.",
    params_model=ReconstructStageParams,
    factory=Framewise(_processor),
    input_topics=(
        topics.COLOR,
        topics.DEPTH,
        topics.MASK,
        topics.CALIBRATION,
        topics.TF,
        topics.DRONE_STATE,
        topics.DETECTION,
        topics.ACTOR_TRACK,
    ),
    required_topics=(topics.DEPTH, topics.CALIBRATION, topics.COLOR),
    output_topics={
        topics.RECON_CLOUD: PointCloud.schema_name,
        topics.RECON_POSES: PosesInFrame.schema_name,
        topics.RECON_WINDOW: ReconWindow.schema_name,
        topics.RECON_BODY: SceneUpdate.schema_name,
        topics.RECON_BODY_MODEL: BodyModel.schema_name,
        topics.RECON_BODY_MESH: SceneUpdate.schema_name,
    },
)
