"""What defines a flight: one model composed of the backends' configs and the live loop's settings.

The drone and the camera are discriminated unions of configs that open their backend
(``open``, in the manner of nerfstudio's ``setup()``): adding a backend is one config class and
one entry in ``DroneConfig`` or ``CameraConfig``. The detector and the safety module take their
sub-models unchanged; the planner's parameters are built from ``plan`` and the safety limits it
lives under (``LivePlanParams.stage_params``), so every setting has one default. ``ppacap fly``
flattens this model into its options (``ppacap.cli.params``).
"""

from __future__ import annotations

import math
from enum import Enum
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, ClassVar, Literal, get_args

import numpy as np
from pydantic import Field, model_validator

from ppacap.artifacts.container import Compression
from ppacap.backends.mavlink.link import Engage
from ppacap.errors import PpacapError
from ppacap.geometry.camera import CameraPreset
from ppacap.live.acquire import Acquire, AcquireParams
from ppacap.live.safety import SafetyParams
from ppacap.messages.images import DepthCodec
from ppacap.pipeline.stage import Params
from ppacap.planning.coverage import CoverageParams
from ppacap.planning.follow import FollowParams
from ppacap.planning.ppa import DEFAULT_OBJECTIVE, Objective
from ppacap.sim.body import PHENOTYPES, BodyShape, SurfaceDetail, surface_detail
from ppacap.sim.path import Scenario
from ppacap.stages.perception import DetectBackend, DetectParams

if TYPE_CHECKING:
    from ppacap.backends.camera import CameraBackend
    from ppacap.backends.drone import DroneBackend
    from ppacap.stages.plan import PlanStageParams


class FlyPlanner(str, Enum):
    """Who moves the drone: a planner the registry marks live (ppacap.planning.planners.PLANNERS), run
    by the live loop, or the simulator's scripted follow behaviour (tests keep the two in step)."""

    PPA_CUBOID = "ppa-cuboid"
    PPA_OBSERVED = "ppa-observed"
    PPA_COMPLETE = "ppa-complete"
    GREEDY = "greedy"
    NONE = "none"
    FOLLOW = "follow"


class LivePlanParams(Params):
    """The live loop's planner; its safety radius, step and altitude limits are the safety module's."""

    planner: FlyPlanner = Field(
        FlyPlanner.PPA_CUBOID,
        description="The live loop's planner (ppa-cuboid, ppa-observed, ppa-complete, greedy, none) or follow (scripted, sim camera only)",
    )
    objective: Objective = Field(DEFAULT_OBJECTIVE, description="ppa-*: the PPA term (front-cos, abs-cos or pixel-density)")
    actor_height_m: float = Field(1.7, gt=0.3, le=2.5, description="Actor height for the planner's cuboid")
    margin_m: float = Field(
        0.5, ge=0.0, description="The planner keeps this much more than the safety radius, so tracking error stays outside it"
    )
    coverage: CoverageParams = Field(CoverageParams(), description="ppa-complete: what it remembers of the actor and how much that counts")

    def stage_params(self, safety: SafetyParams, *, camera_preset: CameraPreset) -> PlanStageParams:
        """The plan stage's parameters for this planner under the safety module's limits (T is its step limit)."""
        from ppacap.planning.planners import Planner
        from ppacap.stages.plan import ActorSource, PlanStageParams

        return PlanStageParams(
            planner=Planner(self.planner.value), objective=self.objective, actor=ActorSource.TRACK,
            safe_radius_m=safety.safe_radius_m + self.margin_m, max_step_m=safety.max_step_m,
            min_altitude_m=safety.min_altitude_m, actor_height_m=self.actor_height_m, camera_preset=camera_preset,
            coverage=self.coverage,
        )  # fmt: skip


class BodyParams(Params):
    """The simulated actor's body: its anny phenotype, each in [0, 1] (0.5 is the model's average), and its clothing and hair."""

    gender: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: 0 female, 1 male")
    age: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: age")
    muscle: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: muscle")
    weight: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: weight")
    height: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: height")
    proportions: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: proportions")
    surface_detail_m: float = Field(
        0.03, ge=0.0, le=0.1,
        description="Loose clothing and hair, up to this far off the anny surface (m; seeded by the flight's seed); 0: the bare anny body",
    )  # fmt: skip

    def shape(self) -> BodyShape:
        return BodyShape(**self.model_dump(include=set(PHENOTYPES)))

    def detail(self, *, seed: int) -> SurfaceDetail | None:
        """The clothing and hair of a flight with this seed (None: the bare body)."""
        return surface_detail(self.surface_detail_m, seed=seed)

    @classmethod
    def of(cls, shape: BodyShape) -> BodyParams:
        """The body of a shape, with the default clothing and hair."""
        return cls(**{name: getattr(shape, name) for name in PHENOTYPES})


class SimCameraConfig(Params):
    """The simulated actor, rendered from the pose the drone reports."""

    simulated: ClassVar[bool] = True
    """Has the actor's ground truth (the truth detector and the follow planner need it)."""

    kind: Literal["sim"] = Field("sim", description="The camera backend")
    duration_s: float = Field(10.0, gt=0.0, le=3600.0, description="Flight time (sim camera; a real camera flies until stopped)")
    scenario: Scenario = Field(Scenario.LINE, description="Actor path: line, circle, waypoints or stop-and-turn")
    speed_mps: float = Field(1.0, ge=0.0, le=1.5, description="Actor walking speed")
    mesh_rate_hz: float = Field(1.0, ge=0.0, description="Rate of the actor mesh preview (foxglove.SceneUpdate); 0: none")
    body: BodyParams = Field(BodyParams(), description="The actor's body shape, clothing and hair")

    def open(self, flight: FlightParams, *, realtime: bool) -> CameraBackend:
        from ppacap.sim.world import SimCamera

        return SimCamera(
            flight.camera_preset.spec(), scenario=self.scenario, duration_s=self.duration_s, speed_mps=self.speed_mps,
            shape=self.body.shape(), detail=self.body.detail(seed=flight.seed), seed=flight.seed, mesh_rate_hz=self.mesh_rate_hz,
            realtime=realtime,
        )  # fmt: skip


class RealSenseConfig(Params):
    """An Intel RealSense: a live device, or a recorded .bag played in real time."""

    simulated: ClassVar[bool] = False

    kind: Literal["realsense"] = Field("realsense", description="The camera backend")
    bag: Path | None = Field(
        None, description="realsense: play this recording (.bag, or .db3 from SDK 2.57+) in real time instead of a live device"
    )
    serial: str | None = Field(None, description="realsense: the device's serial number (default: the first one)")

    def open(self, flight: FlightParams, *, realtime: bool) -> CameraBackend:
        """A real camera runs on its own clock, so ``realtime`` changes nothing."""
        from ppacap.backends.realsense import RealSenseCamera

        spec = flight.camera_preset.spec()
        return RealSenseCamera(self.bag, serial=self.serial, width_px=spec.width_px, height_px=spec.height_px, rate_hz=spec.rate_hz)


class SimDroneConfig(Params):
    """The built-in kinematic drone."""

    in_simulation: ClassVar[bool] = True
    """Flies in the simulated world on its clock, placed from the camera's actor truth (so the
    camera opens first); a real vehicle is on the wall clock and contacted before the camera."""

    kind: Literal["sim"] = Field("sim", description="The drone backend")
    localization_noise_m: float = Field(0.0, ge=0.0, description="Std. dev. of the noise on the reported drone position (sim drone)")
    start_yaw_offset_rad: float = Field(
        0.0, description="Start the sim drone turned by this much (counter-clockwise) from facing the actor: 3.14 faces away"
    )

    def open(self, flight: FlightParams, camera: CameraBackend | None) -> DroneBackend:
        """Behind the actor at the follow distance and height, camera settled on it (or turned away from it by the offset)."""
        from ppacap.backends.drone import Setpoint
        from ppacap.planning.follow import follow_setpoint
        from ppacap.sim.drone import SimDrone

        start = camera.actor_truth() if camera is not None else None
        if start is None:
            raise PpacapError("the sim drone flies in the simulated world: it needs --camera sim")
        behind = follow_setpoint(start.xy_m, start.yaw_rad, 0.0, flight.follow)
        c, s = math.cos(self.start_yaw_offset_rad), math.sin(self.start_yaw_offset_rad)
        view = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ (behind.look_at_m - behind.position_m)
        setpoint = Setpoint(position_m=behind.position_m, look_at_m=behind.position_m + view)
        drone = SimDrone(
            position_m=setpoint.position_m, yaw_rad=math.atan2(view[1], view[0]), localization_sigma_m=self.localization_noise_m,
            seed=flight.seed + 1,
        )  # fmt: skip
        drone.send_setpoint(setpoint)
        drone.advance(1e-3)  # settle yaw and gimbal on the actor before the first frame
        return drone


class MavlinkConfig(Params):
    """A PX4 or ArduPilot vehicle (or SITL) over MAVLink 2."""

    in_simulation: ClassVar[bool] = False

    kind: Literal["mavlink"] = Field("mavlink", description="The drone backend")
    connect: str = Field(
        "udpin:0.0.0.0:14540",
        description="mavlink: pymavlink connection (udpin:HOST:PORT listens, as for PX4's offboard port; tcp:HOST:PORT; /dev/ttyACM0,57600)",
    )
    signing_key: Path | None = Field(
        None, description="mavlink: MAVLink 2 signing key file (64 hex digits); unsigned traffic is then refused"
    )
    engage: Engage = Field(
        Engage.AUTO, description="mavlink: auto (request OFFBOARD / GUIDED once) or operator (wait for the operator's switch)"
    )
    link_timeout_s: float = Field(
        2.5, gt=1.0, description="mavlink: stop commanding when no heartbeat came for this long (vehicles send them at 1 Hz)"
    )
    heartbeat_timeout_s: float = Field(
        10.0, gt=0.0, description="mavlink: give up when no vehicle heartbeat arrives within this at the start"
    )
    vehicle_sysid: int | None = Field(
        None, ge=1, le=255, description="mavlink: the system id of the vehicle to command (default: the only vehicle heard at the start)"
    )

    def open(self, flight: FlightParams, camera: CameraBackend | None) -> DroneBackend:
        """Connect and wait for the vehicle's position (the camera, not yet open, is not needed)."""
        from ppacap.backends.mavlink.link import MavlinkDrone, load_signing_key

        key = load_signing_key(self.signing_key) if self.signing_key is not None else None
        drone = MavlinkDrone(
            self.connect, signing_key=key, engage=self.engage, heartbeat_timeout_s=self.heartbeat_timeout_s,
            link_timeout_s=self.link_timeout_s, limits=flight.safety.vehicle_limits(), vehicle_sysid=self.vehicle_sysid,
        )  # fmt: skip
        try:
            drone.wait_for_position(self.heartbeat_timeout_s)
        except PpacapError:
            drone.close()
            raise
        return drone


DroneConfig = Annotated[SimDroneConfig | MavlinkConfig, Field(discriminator="kind")]
"""Every drone backend ``ppacap fly`` can fly: register a new one here."""
CameraConfig = Annotated[SimCameraConfig | RealSenseConfig, Field(discriminator="kind")]
"""Every camera backend ``ppacap fly`` can film with: register a new one here."""


class FlightParams(Params):
    """Everything that defines a flight; the same model makes ``ppacap fly``'s options."""

    INHERITED: ClassVar[dict[str, str]] = {"detector.seed": "seed"}

    seed: int = Field(0, ge=0, description="Seed of every random process (path, noise, textures, keypoint noise)")
    camera_preset: CameraPreset = Field(
        CameraPreset.D435, description="d435 (640x480), d435-424x240 (both with stereo depth noise) or paper (1920x1080, exact depth)"
    )
    compression: Compression = Field(
        Compression.ZSTD,
        description="Chunk compression: zstd (25% smaller than none over PNG depth, for about 1% more of a core), lz4 or none",
    )
    depth_codec: DepthCodec = Field(
        DepthCodec.PNG, description="How /camera/depth is stored: png (16-bit PNG, lossless, about 6x smaller) or raw (RawImage 16UC1)"
    )
    drone: DroneConfig = Field(SimDroneConfig(), description="sim (built in) or mavlink (PX4 / ArduPilot at --connect)")
    camera: CameraConfig = Field(SimCameraConfig(), description="sim (the simulated actor) or realsense")
    plan: LivePlanParams = Field(LivePlanParams(), description="The live loop's planner")
    safety: SafetyParams = Field(SafetyParams(), description="The safety module's limits on every setpoint")
    detector: DetectParams = Field(
        DetectParams(), description="The live loop's person detector (truth reads the simulation: a real camera detects with pose)"
    )
    follow: FollowParams = Field(FollowParams(), description="The start behind the actor (and the follow planner)")
    acquire: AcquireParams = Field(AcquireParams(), description="While the actor is not in view (no track yet, or it was lost)")

    @model_validator(mode="before")
    @classmethod
    def _detector_for_the_camera(cls, data: Any) -> Any:
        """The default detector, truth, needs the simulation's ground truth: a real camera gets pose (the shipped BlazePose)."""
        if not isinstance(data, dict):
            return data
        camera = data.get("camera")
        kind = camera.get("kind", "sim") if isinstance(camera, dict) else getattr(camera, "kind", "sim")
        members = {member.model_fields["kind"].default: member for member in get_args(get_args(CameraConfig)[0])}
        if kind not in members or members[kind].simulated:
            return data
        detector = data.get("detector")
        if detector is None:
            return {**data, "detector": {"backend": DetectBackend.POSE}}
        if isinstance(detector, dict) and DetectBackend(detector.get("backend", DetectBackend.TRUTH)) is DetectBackend.TRUTH:
            return {**data, "detector": {**detector, "backend": DetectBackend.POSE}}
        if isinstance(detector, DetectParams) and detector.backend is DetectBackend.TRUTH:
            return {**data, "detector": detector.model_copy(update={"backend": DetectBackend.POSE})}
        return data

    def check(self) -> None:
        """Combinations no backend can fly, as one clear error."""
        if self.drone.in_simulation and not self.camera.simulated:
            raise PpacapError(f"--camera {self.camera.kind} films a real scene: it needs --drone mavlink")
        if not self.camera.simulated and self.plan.planner is FlyPlanner.FOLLOW:
            raise PpacapError("--planner follow reads the simulated actor: it needs --camera sim")
        if self.detector.backend is DetectBackend.ONNX and self.detector.model is None:
            raise PpacapError("--detector onnx needs --detector-model FILE")
        files = {"--detector-model": self.detector.model, "--realsense-bag": getattr(self.camera, "bag", None)}
        for option, path in files.items():
            if path is not None and not path.is_file():  # read only once the vehicle answers: refused now
                raise PpacapError(f"{path}: no such file ({option})")
        if self.plan.planner is FlyPlanner.FOLLOW and self.acquire.mode is not Acquire.HOLD:
            raise PpacapError(f"--acquire {self.acquire.mode.value} is the live loop's: --planner follow flies without it")
        if self.plan.planner is FlyPlanner.FOLLOW and self.follow.distance_m <= self.safety.safe_radius_m:
            raise PpacapError(
                f"--follow-distance-m {self.follow.distance_m:g} must exceed --safe-radius-m {self.safety.safe_radius_m:g}: "
                "the follow planner's setpoints do not pass the safety module's radius check"
            )
