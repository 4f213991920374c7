"""ppacap's own message types (schema names ``ppacap.*``).

Schemas only grow: new fields are appended with defaults, readers ignore unknown fields, and a
breaking change gets a new schema name (for example ``ppacap.ActorTrack2``).
Times are integer nanoseconds (``stamp_ns``), equal to the MCAP log time of the message.
"""

from __future__ import annotations

from enum import IntEnum
from typing import Self

from pydantic import Field, model_validator

from ppacap.messages.base import Message, Struct
from ppacap.messages.foxglove import Pose, Vector3

COCO_KEYPOINTS: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear",
    "left_shoulder", "right_shoulder", "left_elbow", "right_elbow",
    "left_wrist", "right_wrist", "left_hip", "right_hip",
    "left_knee", "right_knee", "left_ankle", "right_ankle",
)  # fmt: skip
"""The 17 COCO keypoints, in the order every Detection stores them."""


class BoundingBox(Struct):
    """Axis-aligned box in pixel coordinates (pixel centres at integer + 0.5, docs/conventions.md)."""

    x_min_px: float = Field(description="Left edge")
    y_min_px: float = Field(description="Top edge")
    x_max_px: float = Field(description="Right edge")
    y_max_px: float = Field(description="Bottom edge")

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.x_max_px < self.x_min_px or self.y_max_px < self.y_min_px:
            raise ValueError(f"box edges out of order: x {self.x_min_px}..{self.x_max_px}, y {self.y_min_px}..{self.y_max_px}")
        return self


class Keypoint2D(Struct):
    x_px: float = Field(0.0, description="Column in pixels")
    y_px: float = Field(0.0, description="Row in pixels")
    score: float = Field(0.0, ge=0.0, le=1.0, description="Confidence; 0 when not detected")
    visible: bool = Field(
        False, description="Detected (truth: and not hidden by the body; pose: its visibility, which occlusion hardly lowers, is high)"
    )


class Detection(Message):
    """The actor detected in one camera image: box and 17 COCO keypoints."""

    schema_name = "ppacap.Detection"
    stamp_ns: int = Field(description="Time of the image, ns")
    frame_id: str = Field(description="Camera optical frame of the image")
    bbox: BoundingBox
    score: float = Field(ge=0.0, le=1.0, description="Detection confidence")
    keypoints: list[Keypoint2D] = Field(
        min_length=len(COCO_KEYPOINTS),
        max_length=len(COCO_KEYPOINTS),
        description="COCO order (ppacap.messages.COCO_KEYPOINTS)",
    )
    backend: str = Field("", description="Detector that produced it (truth, onnx, ...)")


class YawSource(IntEnum):
    """Where a yaw estimate came from; NONE means the message carries no yaw."""

    NONE = 0
    MLP = 1
    VELOCITY = 2
    FUSED = 3
    TRUTH = 4


class ActorObservation(Message):
    """One measurement of the actor's ground-plane pose (x, y, yaw) in the world frame."""

    schema_name = "ppacap.ActorObservation"
    stamp_ns: int = Field(description="Time of the image it came from, ns")
    frame_id: str = Field("world", description="Frame of x, y, yaw")
    x_m: float = Field(description="Ground-plane x")
    y_m: float = Field(description="Ground-plane y")
    covariance_xy_m2: list[float] = Field(min_length=4, max_length=4, description="2x2 row-major covariance of (x, y)")
    yaw_rad: float = Field(0.0, description="Heading about +z from +x; valid unless yaw_source is NONE")
    yaw_variance_rad2: float = Field(0.0, ge=0.0, description="Variance of yaw_rad")
    yaw_source: YawSource = Field(YawSource.NONE, description="Origin of yaw_rad")


class TrackStatus(IntEnum):
    TRACKING = 0
    COASTING = 1
    LOST = 2


class ActorTrack(Message):
    """The tracker's filtered actor state after one update."""

    schema_name = "ppacap.ActorTrack"
    stamp_ns: int = Field(description="Time of the state, ns")
    frame_id: str = Field("world", description="Frame of the state")
    state_names: list[str] = Field(description="Names of the state entries, e.g. x_m, y_m, yaw_rad")
    state: list[float] = Field(description="Filter state, in state_names order")
    covariance: list[float] = Field(description="Row-major covariance, len(state)^2 entries")
    status: TrackStatus = Field(description="TRACKING, COASTING (no recent update) or LOST")
    missed_updates: int = Field(0, ge=0, description="Consecutive frames without an accepted update")

    @model_validator(mode="after")
    def _square(self) -> Self:
        n = len(self.state)
        if len(self.state_names) != n or len(self.covariance) != n * n:
            raise ValueError(f"{len(self.state_names)} names, {n} state entries and {len(self.covariance)} covariance entries disagree")
        return self


class Constraint(IntEnum):
    STEP = 0
    SAFETY = 1
    MIN_ALTITUDE = 2
    GEOFENCE = 3


class PlanStatus(IntEnum):
    PLANNED = 0
    """The planner chose a view (possibly the current one, when nothing better is in reach)."""
    HOLD = 1
    """The planner could not plan (see reason) and keeps the current position."""
    RECOVERY = 2
    """The drone started inside the safety radius or below the altitude floor and moves out."""


class ViewPlan(Message):
    """The next camera view chosen by a planner."""

    schema_name = "ppacap.ViewPlan"
    stamp_ns: int = Field(description="Planning time, ns")
    frame_id: str = Field("world", description="Frame of target_pose and look_at")
    planner: str = Field(description="Planner name (none, greedy, ppa-cuboid, ...)")
    target_pose: Pose = Field(description="world_from_camera of the planned view")
    look_at: Vector3 = Field(default_factory=Vector3, description="Point the camera aims at")
    ppa_before: float = Field(0.0, description="Objective at the current view")
    ppa_after: float = Field(0.0, description="Objective at the planned view")
    active_constraints: list[Constraint] = Field(default_factory=list, description="Constraints that bound the step")
    iterations: int = Field(0, ge=0, description="Optimizer sub-steps taken")
    status: PlanStatus = Field(PlanStatus.PLANNED, description="PLANNED, HOLD or RECOVERY")
    reason: str = Field("", description="Why the plan holds, recovers or stopped where it did")
    objective: str = Field("", description="What ppa_before and ppa_after measure (a PPA variant or a metric)")


class CoverageState(Message):
    """The ppa-complete planner's memory after one frame: how much view each patch of the actor has had so far."""

    schema_name = "ppacap.CoverageState"
    stamp_ns: int = Field(description="Time of the last frame observed, ns")
    frame_id: str = Field("actor", description="The patches' frame: x along the actor's heading, z up, origin on the ground")
    sectors: int = Field(ge=1, description="Patches around the actor's elliptic cylinder (sector 0 faces the heading, counter-clockwise)")
    bands: int = Field(ge=1, description="Patches up the cylinder; patch k * bands + m is sector k, band m, and the last is the top")
    observed_s: list[float] = Field(
        default_factory=list, description="Per patch: seconds' worth of frontal view from the safety radius so far"
    )
    lack: list[float] = Field(default_factory=list, description="Per patch: exp(-observed_s / saturation_s), 1 for never seen")
    saturation_s: float = Field(0.0, ge=0.0, description="The saturation time of lack")
    completeness: float = Field(0.0, ge=0.0, le=1.0, description="The planner's weight of lack against plain PPA")


class DroneSource(IntEnum):
    SIM = 0
    MAVLINK = 1
    RECORDED = 2


class DroneState(Message):
    """The drone's reported state."""

    schema_name = "ppacap.DroneState"
    stamp_ns: int = Field(description="Time of the state, ns")
    frame_id: str = Field("world", description="Frame of pose and velocity")
    pose: Pose = Field(description="world_from_drone")
    velocity_mps: Vector3 = Field(default_factory=Vector3, description="Velocity in frame_id")
    gimbal_pitch_rad: float = Field(0.0, description="Camera pitch below the horizon (positive down)")
    source: DroneSource = Field(DroneSource.SIM, description="Where the state came from")
    mode: str = Field("", description="Autopilot mode, when known")


class NamedValue(Struct):
    """One named number (a map entry; Foxglove's schema parser has no maps)."""

    name: str
    value: float


class ActorTruth(Message):
    """Simulation ground truth: everything needed to regenerate the actor's exact mesh."""

    schema_name = "ppacap.ActorTruth"
    stamp_ns: int = Field(description="Simulation time, ns")
    frame_id: str = Field("world", description="Frame of world_from_actor")
    model: str = Field(description="Body model name, e.g. anny")
    model_version: str = Field("", description="Body model package version")
    shape: list[NamedValue] = Field(default_factory=list, description="Body-shape parameters")
    world_from_actor: Pose = Field(description="Root pose of the actor")
    speed_mps: float = Field(0.0, ge=0.0, description="Walking speed")
    gait_phase: float = Field(0.0, ge=0.0, lt=1.0, description="Gait cycle phase in [0, 1)")
    pose_params: list[float] = Field(default_factory=list, description="Model-specific joint parameters, flattened")
    surface_detail_m: float = Field(
        0.0, ge=0.0, description="Largest offset of the simulated clothing and hair along the model's vertex normals, m; 0: the bare model"
    )
    surface_detail_seed: int = Field(0, description="Seed of the simulated clothing and hair")


class ReconWindow(Message):
    """How one reconstruction window was made (its cloud is on /recon/cloud at the same time)."""

    schema_name = "ppacap.ReconWindow"
    stamp_ns: int = Field(description="Time of the window's reference frame, ns")
    frame_stamps_ns: list[int] = Field(description="Times of the frames fused, ns")
    points: int = Field(0, ge=0, description="Points in the merged, downsampled cloud")
    registration: str = Field("", description="colored-icp or none")
    fitness: list[float] = Field(default_factory=list, description="Per registered frame: fraction of its points matched")
    rmse_m: list[float] = Field(default_factory=list, description="Per registered frame: inlier RMSE")
    accepted: list[bool] = Field(default_factory=list, description="Per registered frame: alignment kept (else the recorded pose)")
    fallback: bool = Field(False, description="Some frame fell back to its recorded pose")
    skipped: bool = Field(False, description="The window was not fused (see reason)")
    reason: str = Field("", description="Why a window was skipped or fell back")
    actor_pixels: int = Field(
        0, ge=0, description="Actor pixels with a depth reading in the window's frames, before the mixed-pixel filter"
    )
    mixed_pixels: int = Field(0, ge=0, description="Of them, those the mixed-pixel filter dropped before back-projection")


class BodyPose(Struct):
    """The fitted body at one frame."""

    stamp_ns: int = Field(description="Time of the frame, ns")
    world_from_actor: Pose = Field(description="Where the body stands: yaw about z and the ground point below the pelvis")
    pose_params: list[float] = Field(default_factory=list, description="Model-specific joint parameters, flattened (as ActorTruth's)")
    fitted: bool = Field(True, description="Fitted to the frame (else interpolated between fitted frames)")


class BodyModel(Message):
    """The whole-body model of a flight: one fitted shape, a pose per frame and the fused surface detail."""

    schema_name = "ppacap.BodyModel"
    stamp_ns: int = Field(description="Time of the flight's first fitted frame, ns")
    model: str = Field(description="Body model name, e.g. anny")
    model_version: str = Field("", description="Body model package version")
    shape: list[NamedValue] = Field(default_factory=list, description="Fitted body-shape parameters")
    poses: list[BodyPose] = Field(default_factory=list, description="The body's pose at every usable frame, in time order")
    vertex_offsets_m: list[float] = Field(
        default_factory=list, description="Per model vertex: the fused surface's offset along the posed vertex normal (0: never seen)"
    )
    vertex_weights: list[float] = Field(default_factory=list, description="Per model vertex: the observation weight fused (0: never seen)")
    vertex_colors: list[int] = Field(default_factory=list, description="Per model vertex: red, green, blue in 0-255, flattened")
    terms: list[NamedValue] = Field(default_factory=list, description="The fit's loss terms at its end (m^2, weighted)")


class LoopStep(Message):
    """One turn of the live loop: what the safety module let through, and how long it took."""

    schema_name = "ppacap.LoopStep"
    stamp_ns: int = Field(description="Time of the camera frame, ns")
    latency_ms: float = Field(ge=0.0, description="From the frame's arrival to the setpoint sent")
    action: str = Field(description="fly, hold or silent (the failsafe's decision)")
    verdict: str = Field("", description="pass, clamped or hold (the safety module's), when flying")
    reasons: list[str] = Field(default_factory=list, description="Why the setpoint was clamped or held")
    setpoint: Vector3 = Field(default_factory=Vector3, description="Camera position commanded, world frame")
