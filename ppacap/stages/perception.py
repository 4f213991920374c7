"""The perception stages: ``detect``, ``localize``, ``heading`` and ``track``.

Each works frame by frame (the messages of one instant; offline runs group their input into
frames with ``FrameStream``), so the same processors run offline and in the live loop; a frame it
cannot use (no actor, too few keypoints) gives no output or a status, never an exception.
"""

from __future__ import annotations

import math
from enum import Enum
from pathlib import Path

import numpy as np
from pydantic import Field, computed_field

from ppacap import topics
from ppacap.errors import PpacapError
from ppacap.geometry.camera import intrinsics
from ppacap.messages.foxglove import CameraCalibration, CompressedImage, ImageAnnotations
from ppacap.messages.images import decode_color, decode_mask
from ppacap.messages.ppacap import ActorObservation, ActorTrack, ActorTruth, BoundingBox, Detection, DroneState, Keypoint2D, YawSource
from ppacap.perception.blazepose import BlazePose, shipped_model_paths
from ppacap.perception.detect import KeypointNoise, box_from_mask, detection_annotations, truth_keypoints
from ppacap.perception.heading import HeadingModel, bearing, features, shipped_model_path
from ppacap.perception.localize import BoxEdge, localize_box
from ppacap.perception.track import Tracker, TrackParams
from ppacap.perception.yolo import YoloPose, choose
from ppacap.pipeline.cache import file_digest
from ppacap.pipeline.frames import Frame, FrameProcessor, Framewise, camera_position, world_from_camera
from ppacap.pipeline.stage import Envelope, Params, Stage, StageWarning


def _intrinsics(frame: Frame) -> tuple[np.ndarray, CameraCalibration] | None:
    calibration = frame.get(topics.CALIBRATION, CameraCalibration)
    if calibration is None:
        return None
    return intrinsics(calibration), calibration


class DetectBackend(str, Enum):
    TRUTH = "truth"
    """Simulation: box from the mask, keypoints from the true 3D keypoints (noise, dropout, occlusion)."""
    ONNX = "onnx"
    """A YOLO-pose ONNX model file that the user supplies (--model), run with onnxruntime."""
    POSE = "pose"
    """BlazePose, shipped with ppacap (ppacap.perception.blazepose): any colour image, real or rendered."""


class DetectParams(Params):
    backend: DetectBackend = Field(
        DetectBackend.TRUTH, description="truth (simulation), pose (BlazePose, shipped) or onnx (a YOLO-pose model file)"
    )
    noise_px: float = Field(2.0, ge=0.0, description="truth: std. dev. of the keypoint pixel noise")
    dropout: float = Field(0.05, ge=0.0, le=1.0, description="truth: chance that a keypoint is not detected")
    seed: int = Field(0, ge=0, description="truth: seed of the noise and dropout")
    model: Path | None = Field(None, description="onnx: the YOLO-pose .onnx file (e.g. an Ultralytics yolov8n-pose export)")
    score_threshold: float = Field(0.25, ge=0.0, le=1.0, description="onnx: lowest person score kept")
    iou_threshold: float = Field(0.45, ge=0.0, le=1.0, description="onnx: boxes overlapping more than this are suppressed (NMS)")
    keypoint_threshold: float = Field(
        0.5, ge=0.0, le=1.0, description="onnx: lowest keypoint confidence counted as visible; pose: lowest landmark visibility"
    )
    pose_detection_score: float = Field(0.5, ge=0.0, le=1.0, description="pose: lowest person detector score kept (MediaPipe's 0.5)")
    pose_presence: float = Field(
        0.5, ge=0.0, le=1.0, description="pose: lowest landmark-model presence score for a person to be reported and tracked"
    )

    @computed_field(description="Digest of the model files (onnx: the user's, pose: the shipped ones): new ones invalidate the cache")  # type: ignore[prop-decorator]  # mypy limitation, as pydantic documents
    @property
    def model_sha256(self) -> str:
        if self.backend is DetectBackend.POSE:
            return ",".join(file_digest(path) if path.is_file() else "missing" for path in shipped_model_paths())
        return file_digest(self.model) if self.backend is DetectBackend.ONNX and self.model is not None else ""


class DetectProcessor(FrameProcessor):
    """Detects frame by frame; the truth backend poses ``batch`` frames at once (``regenerate_many``),
    their detections coming when the batch is full: one for the live loop, ``BATCH`` offline."""

    BATCH = 8

    def __init__(self, params: DetectParams, *, batch: int = 1) -> None:
        self.params = params
        self._batch = batch
        self._pending: list[Frame] = []
        self._rng = np.random.default_rng(params.seed)
        self._noise = KeypointNoise(sigma_px=params.noise_px, dropout=params.dropout)
        self._truths = 0
        self.warnings: list[StageWarning] = []
        self._model: YoloPose | None = None
        self._pose: BlazePose | None = None
        self._previous: BoundingBox | None = None
        self._prior: BoundingBox | None = None
        if params.backend is DetectBackend.ONNX:
            if params.model is None:
                raise PpacapError("the onnx backend needs --model FILE.onnx (a YOLO-pose export)")
            self._model = YoloPose(params.model)
        elif params.backend is DetectBackend.POSE:
            self._pose = BlazePose(
                min_detection_score=params.pose_detection_score, min_presence=params.pose_presence,
                min_visibility=params.keypoint_threshold,
            )  # fmt: skip

    @classmethod
    def batched(cls, params: DetectParams) -> DetectProcessor:
        """For offline runs, where detections may wait: ``BATCH`` frames posed at once."""
        return cls(params, batch=cls.BATCH)

    def on_frame(self, frame: Frame) -> list[Envelope]:
        """Detect in one complete frame: now with the model backends, once the batch is full with truth."""
        if self._pose is not None:
            return self._detect_pose(frame, model=self._pose)
        if self._model is not None:
            return self._detect_onnx(frame, model=self._model)
        self._pending.append(frame)
        return self._detect() if len(self._pending) >= self._batch else []

    def finish_frames(self) -> list[Envelope]:
        """The last batch; refuse a truth run that found no simulated actor at all."""
        if self._model is not None or self._pose is not None:
            return []
        out = self._detect()
        if self._truths == 0:
            raise PpacapError(f"the truth backend needs {topics.ACTOR_TRUTH} and {topics.MASK} (a simulated flight)")
        return out

    def set_prior(self, box: BoundingBox | None) -> None:
        """The box the caller (the live loop's tracker) predicts for the next frame: the pose backend's prior."""
        self._prior = box

    def _color(self, frame: Frame) -> tuple[CompressedImage, np.ndarray] | None:
        """The frame's colour image, decoded; None (with a warning when unreadable) if it has none."""
        color = frame.get(topics.COLOR, CompressedImage)
        if color is None:
            return None
        try:
            return color, decode_color(color)
        except PpacapError as exc:
            self.warnings.append(
                StageWarning(f"frame at {frame.stamp_ns / 1e9:.3f} s skipped: {exc}", "frames", "skipped", "unreadable image")
            )
            return None

    def _detect_pose(self, frame: Frame, *, model: BlazePose) -> list[Envelope]:
        found = self._color(frame)
        if found is None:
            return []
        color, rgb = found
        prior, self._prior = self._prior, None
        result = model.detect(rgb, prior=prior)
        if result is None:
            return []  # no person this frame: no detection (the tracker coasts)
        return _detection(frame, color, result.box, result.score, result.keypoints, backend="pose")

    def _detect_onnx(self, frame: Frame, *, model: YoloPose) -> list[Envelope]:
        found = self._color(frame)
        if found is None:
            return []
        color, rgb = found
        params = self.params
        candidates = model.candidates(
            rgb, score_threshold=params.score_threshold, iou_threshold=params.iou_threshold,
            keypoint_threshold=params.keypoint_threshold,
        )  # fmt: skip
        actor = choose(candidates, self._previous)
        if actor is None:
            return []  # no person this frame: no detection (the tracker coasts)
        self._previous = actor.box
        return _detection(frame, color, actor.box, actor.score, actor.keypoints, backend="onnx")

    def _detect(self) -> list[Envelope]:
        from ppacap.sim.actor import regenerate_many

        frames, self._pending = self._pending, []
        usable = []
        for frame in frames:
            truth = frame.get(topics.ACTOR_TRUTH, ActorTruth)
            mask_image = frame.get(topics.MASK, CompressedImage)
            camera = _intrinsics(frame)
            pose = world_from_camera(frame)
            if truth is not None and mask_image is not None and camera is not None and pose is not None:
                try:
                    usable.append((frame, truth, decode_mask(mask_image), camera, pose))
                except PpacapError as exc:
                    self.warnings.append(
                        StageWarning(f"frame at {frame.stamp_ns / 1e9:.3f} s skipped: {exc}", "frames", "skipped", "unreadable image")
                    )
        self._truths += len(usable)
        out: list[Envelope] = []
        rebuilt = regenerate_many([u[1] for u in usable])
        for (frame, _, mask, (k, calibration), pose), actor in zip(usable, rebuilt, strict=True):
            box = box_from_mask(mask)
            if box is None:
                continue  # no actor in view: no detection this frame
            keypoints = truth_keypoints(
                actor.keypoints_m, actor.vertices_m, actor.triangles, k, pose, (calibration.width, calibration.height),
                noise=self._noise, rng=self._rng,
            )  # fmt: skip
            detection = Detection(stamp_ns=frame.stamp_ns, frame_id="camera", bbox=box, score=1.0, keypoints=keypoints, backend="truth")
            out += [
                Envelope.of(topics.DETECTION, detection),
                Envelope.of(topics.DETECTION_OVERLAY, detection_annotations(detection), frame.stamp_ns),
            ]
        return out


def _detection(
    frame: Frame, color: CompressedImage, box: BoundingBox, score: float, keypoints: list[Keypoint2D], *, backend: str
) -> list[Envelope]:
    """A model backend's detection in a colour image, with its overlay."""
    detection = Detection(
        stamp_ns=frame.stamp_ns, frame_id=color.frame_id or "camera", bbox=box,
        score=float(np.clip(score, 0.0, 1.0)), keypoints=keypoints, backend=backend,
    )  # fmt: skip
    return [
        Envelope.of(topics.DETECTION, detection),
        Envelope.of(topics.DETECTION_OVERLAY, detection_annotations(detection), frame.stamp_ns),
    ]


def _detect_needs(params: DetectParams) -> tuple[str, ...]:
    """The images the backend detects in: the simulation's truth and mask, or the colour image."""
    if params.backend is DetectBackend.TRUTH:
        return (topics.ACTOR_TRUTH, topics.MASK, topics.CALIBRATION)
    return (topics.COLOR,)


DETECT = Stage(
    name="detect",
    version=1,
    summary="Detect the actor in every image: a box and 17 COCO keypoints, with an overlay for viewing.",
    params_model=DetectParams,
    factory=Framewise(DetectProcessor, offline=DetectProcessor.batched),
    input_topics=(topics.COLOR, topics.MASK, topics.CALIBRATION, topics.TF, topics.DRONE_STATE, topics.ACTOR_TRUTH),
    output_topics={topics.DETECTION: Detection.schema_name, topics.DETECTION_OVERLAY: ImageAnnotations.schema_name},
    needs=_detect_needs,
)


CUT_PX = 1.0
"""A detection box reaching this close to the image's bottom edge has its feet cut off: its bottom
edge is the image's, not the ground contact, and would put the actor farther away than it is; it
is localized from its top edge (the head) instead."""


class LocalizeParams(Params):
    pixel_sigma_px: float = Field(2.0, gt=0.0, description="Std. dev. of the box's bottom-edge midpoint, pixels")
    depth_offset_m: float = Field(0.1, ge=0.0, description="The body's centre lies this far beyond the box's foot point")
    floor_sigma_m: float = Field(0.1, ge=0.0, description="Std. dev. of where the feet are relative to the body's centre")
    head_height_m: float = Field(1.7, gt=0.3, le=2.5, description="A box with its feet out of view: the height of its top edge")
    head_sigma_m: float = Field(0.15, ge=0.0, description="A box with its feet out of view: std. dev. of that height")


class LocalizeProcessor(FrameProcessor):
    def __init__(self, params: LocalizeParams) -> None:
        self.params = params

    def on_frame(self, frame: Frame) -> list[Envelope]:
        detection = frame.get(topics.DETECTION, Detection)
        camera = _intrinsics(frame)
        pose = world_from_camera(frame)
        if detection is None or camera is None or pose is None:
            return []
        box = detection.bbox
        edge = BoxEdge.HEAD if box.y_max_px >= camera[1].height - CUT_PX else BoxEdge.FEET
        if edge is BoxEdge.HEAD and box.y_min_px <= CUT_PX:
            return []  # cut at the top and the bottom: neither edge says where the actor is
        found = localize_box(
            box, camera[0], pose,
            pixel_sigma_px=self.params.pixel_sigma_px, depth_offset_m=self.params.depth_offset_m, floor_sigma_m=self.params.floor_sigma_m,
            edge=edge, head_height_m=self.params.head_height_m, head_sigma_m=self.params.head_sigma_m,
        )  # fmt: skip
        if found is None:
            return []
        xy, covariance = found
        observation = ActorObservation(
            stamp_ns=frame.stamp_ns, x_m=float(xy[0]), y_m=float(xy[1]), covariance_xy_m2=covariance.ravel().tolist()
        )
        return [Envelope.of(topics.ACTOR_OBSERVATION, observation)]


LOCALIZE = Stage(
    name="localize",
    version=2,
    summary="Place the actor on the ground plane from its detection box and the camera pose (its head when its feet are out of view).",
    params_model=LocalizeParams,
    factory=Framewise(LocalizeProcessor),
    input_topics=(topics.DETECTION, topics.CALIBRATION, topics.TF, topics.DRONE_STATE),
    required_topics=(topics.DETECTION, topics.CALIBRATION, topics.TF),
    output_topics={topics.ACTOR_OBSERVATION: ActorObservation.schema_name},
)


class HeadingParams(Params):
    model: Path | None = Field(None, description="Heading MLP weights (.npz from train-heading; default: the shipped ones)")
    yaw_sigma_deg: float = Field(20.0, gt=0.0, description="Std. dev. reported with each MLP heading")

    @computed_field(description="Content digest of the weights, so that retrained weights invalidate cached results")  # type: ignore[prop-decorator]  # as above
    @property
    def model_sha256(self) -> str:
        return file_digest(self.model if self.model is not None else shipped_model_path())


class HeadingProcessor(FrameProcessor):
    """Adds the MLP's heading to each frame's ActorObservation (yaw_source MLP, or NONE without one)."""

    def __init__(self, params: HeadingParams) -> None:
        self.params = params
        self.model = HeadingModel.load(params.model)

    def on_frame(self, frame: Frame) -> list[Envelope]:
        observation = frame.get(topics.ACTOR_OBSERVATION, ActorObservation)
        if observation is None:
            return []
        detection = frame.get(topics.DETECTION, Detection)
        calibration = frame.get(topics.CALIBRATION, CameraCalibration)
        camera_m = camera_position(frame)
        x = None
        if detection is not None and calibration is not None:
            x = features(detection.keypoints, detection.bbox, image_size=(calibration.width, calibration.height))
        if x is None or camera_m is None:
            out = observation.model_copy(update={"yaw_source": YawSource.NONE, "yaw_rad": 0.0, "yaw_variance_rad2": 0.0})
        else:
            theta = float(self.model.relative_heading(x[None])[0])
            yaw = math.remainder(bearing(camera_m, np.array([observation.x_m, observation.y_m])) + theta, 2 * math.pi)
            out = observation.model_copy(
                update={"yaw_rad": yaw, "yaw_variance_rad2": math.radians(self.params.yaw_sigma_deg) ** 2, "yaw_source": YawSource.MLP}
            )
        return [Envelope.of(topics.ACTOR_OBSERVATION, out)]


HEADING = Stage(
    name="heading",
    version=2,  # 2: the MLP's flags mean "inside the image" (the calibration gives its size), not "unoccluded"
    summary="Estimate the actor's heading from its 2D keypoints with the MLP.",
    params_model=HeadingParams,
    factory=Framewise(HeadingProcessor),
    input_topics=(topics.DETECTION, topics.CALIBRATION, topics.ACTOR_OBSERVATION, topics.TF, topics.DRONE_STATE),
    required_topics=(topics.ACTOR_OBSERVATION,),
    output_topics={topics.ACTOR_OBSERVATION: ActorObservation.schema_name},
)


class TrackProcessor(FrameProcessor):
    """One ActorTrack per frame with a drone state (the frame clock), once the track has started."""

    def __init__(self, params: TrackParams) -> None:
        self.tracker = Tracker(params)

    def on_frame(self, frame: Frame) -> list[Envelope]:
        observation = frame.get(topics.ACTOR_OBSERVATION, ActorObservation)
        if frame.get(topics.DRONE_STATE, DroneState) is None and observation is None:
            return []
        track = self.tracker.step(frame.stamp_ns, observation)
        return [Envelope.of(topics.ACTOR_TRACK, track)] if track is not None else []


TRACK = Stage(
    name="track",
    version=1,
    summary="Track the actor's ground-plane pose (x, y, yaw) with a constant-velocity Kalman filter.",
    params_model=TrackParams,
    factory=Framewise(TrackProcessor),
    input_topics=(topics.ACTOR_OBSERVATION, topics.DRONE_STATE),
    required_topics=(topics.ACTOR_OBSERVATION,),
    output_topics={topics.ACTOR_TRACK: ActorTrack.schema_name},
)
