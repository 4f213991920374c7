"""``ppacap fly``: one flight loop over a drone backend and a camera backend, recorded to MCAP.

Each camera frame: the drone reports its pose, the camera delivers the frame seen from it, the
live loop (detect -> localize -> heading -> track -> plan -> safety, the offline stages'
processors) decides a setpoint, the drone is sent it, and everything goes to the recording on
a worker thread. Drone ``sim`` runs on the simulation clock (faster than real time unless
paced); drone ``mavlink`` flies a PX4 / ArduPilot vehicle on the wall clock. SIGINT and SIGTERM
stop the loop between frames: the drone holds and the recording is closed with its summary.
"""

from __future__ import annotations

import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack, closing, contextmanager
from dataclasses import dataclass
from enum import Enum
from pathlib import Path
from typing import Any, Self

import numpy as np
from pydantic import Field

from ppacap import topics
from ppacap.artifacts.container import Compression, RecordingWriter
from ppacap.backends.camera import CameraBackend, CameraEnded
from ppacap.backends.drone import DroneBackend, Setpoint, drone_from_camera
from ppacap.backends.mavlink.link import Engage
from ppacap.errors import PpacapError
from ppacap.geometry.camera import CameraPreset
from ppacap.geometry.transforms import Transform
from ppacap.live.loop import LiveLoop, StepResult, percentiles_ms, step_message
from ppacap.live.safety import Action
from ppacap.messages import Message
from ppacap.messages.foxglove import FrameTransforms, Log, Time
from ppacap.pipeline.frames import Frame
from ppacap.pipeline.stage import Params
from ppacap.planning.follow import FollowParams, follow_setpoint
from ppacap.planning.ppa import Objective
from ppacap.sim.body import BodyShape, anny_cache_ready
from ppacap.sim.drone import SimDrone
from ppacap.sim.path import Scenario
from ppacap.sim.world import SimCamera
from ppacap.stages.perception import DetectBackend

PLAN_MARGIN_M = 0.5
"""The planner keeps this much more than the safety radius, so tracking error stays outside it."""


class FlyPlanner(str, Enum):
    """Who moves the drone: a planner the registry marks live (ppacap.planning.planners.PLANNERS), run
    by the live loop, or the simulator's scripted follow behaviour (tests keep the two in step)."""

    PPA_CUBOID = "ppa-cuboid"
    GREEDY = "greedy"
    NONE = "none"
    FOLLOW = "follow"


class FlyDrone(str, Enum):
    SIM = "sim"
    """The built-in kinematic drone."""
    MAVLINK = "mavlink"
    """A PX4 or ArduPilot vehicle (or SITL) over MAVLink 2 (--connect)."""


class FlyCamera(str, Enum):
    SIM = "sim"
    """The simulated actor, rendered from the pose the drone reports."""
    REALSENSE = "realsense"
    """An Intel RealSense (live, or a recorded .bag with --realsense-bag)."""


class FlightParams(Params):
    """Everything that defines a flight; the same model makes ``ppacap fly``'s options."""

    duration_s: float = Field(10.0, gt=0.0, le=3600.0, description="Flight time (sim camera; a real camera flies until stopped)")
    scenario: Scenario = Field(Scenario.LINE, description="Actor path: line, circle, waypoints or stop-and-turn")
    seed: int = Field(0, ge=0, description="Seed of every random process (path, noise, textures, keypoint noise)")
    camera_preset: CameraPreset = Field(
        CameraPreset.D435, description="d435 (640x480), d435-424x240 (both with stereo depth noise) or paper (1920x1080, exact depth)"
    )
    speed_mps: float = Field(1.0, ge=0.0, le=1.5, description="Actor walking speed")
    follow_distance_m: float = Field(4.0, gt=0.5, description="Start (and follow planner): horizontal distance from the actor")
    follow_height_m: float = Field(2.0, gt=0.3, description="Start (and follow planner): drone altitude")
    orbit_rate_radps: float = Field(0.15, description="Follow planner: angular rate at which the drone circles the actor")
    localization_noise_m: float = Field(0.0, ge=0.0, description="Std. dev. of the noise on the reported drone position (sim drone)")
    mesh_rate_hz: float = Field(1.0, ge=0.0, description="Rate of the actor mesh preview (foxglove.SceneUpdate); 0: none")
    body_gender: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: 0 female, 1 male")
    body_age: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: age")
    body_muscle: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: muscle")
    body_weight: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: weight")
    body_height: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: height")
    body_proportions: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: proportions")
    compression: Compression = Field(Compression.NONE, description="Chunk compression (none is cheapest while recording)")
    planner: FlyPlanner = Field(
        FlyPlanner.PPA_CUBOID, description="The live loop's planner (ppa-cuboid, greedy, none) or follow (scripted, sim camera only)"
    )
    safe_radius_m: float = Field(3.5, gt=0.0, description="Safety radius around the tracked actor (the planner keeps 0.5 m more)")
    objective: Objective = Field(Objective.FRONT_COS, description="ppa-cuboid: the PPA term (front-cos, abs-cos or pixel-density)")
    max_step_m: float = Field(1.0, gt=0.0, le=5.0, description="T: the longest planned move per frame, also the safety module's step limit")
    actor_height_m: float = Field(1.7, gt=0.3, le=2.5, description="Actor height for the planner's cuboid")
    drone: FlyDrone = Field(FlyDrone.SIM, description="sim (built in) or mavlink (PX4 / ArduPilot at --connect)")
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
    camera: FlyCamera = Field(FlyCamera.SIM, description="sim (the simulated actor) or realsense")
    realsense_bag: Path | None = Field(
        None, description="realsense: play this recording (.bag, or .db3 from SDK 2.57+) in real time instead of a live device"
    )
    realsense_serial: str | None = Field(None, description="realsense: the device's serial number (default: the first one)")
    detector: DetectBackend = Field(
        DetectBackend.TRUTH, description="truth (sim camera only) or onnx (a YOLO-pose model, --detector-model)"
    )
    detector_model: Path | None = Field(None, description="onnx: the YOLO-pose .onnx file")
    frame_timeout_s: float = Field(0.5, gt=0.0, description="Hold when no camera frame arrived for this long")
    geofence_m: float = Field(100.0, gt=0.0, description="Geofence: a square of this half-width around the world origin")
    min_altitude_m: float = Field(1.0, ge=0.0, description="Lowest allowed setpoint altitude")
    max_altitude_m: float = Field(20.0, gt=0.0, description="Highest allowed setpoint altitude")
    max_speed_mps: float = Field(
        3.0, gt=0.0, le=15.0, description="Fastest allowed motion of the setpoint (the safety module's speed limit)"
    )

    def body_shape(self) -> BodyShape:
        return BodyShape(
            gender=self.body_gender, age=self.body_age, muscle=self.body_muscle,
            weight=self.body_weight, height=self.body_height, proportions=self.body_proportions,
        )  # fmt: skip

    def follow(self) -> FollowParams:
        return FollowParams(self.follow_distance_m, self.follow_height_m, self.orbit_rate_radps)

    def check(self) -> None:
        """Combinations no backend can fly, as one clear error."""
        if self.camera is FlyCamera.REALSENSE and self.drone is FlyDrone.SIM:
            raise PpacapError("--camera realsense films a real scene: it needs --drone mavlink")
        if self.camera is FlyCamera.REALSENSE and self.detector is DetectBackend.TRUTH:
            raise PpacapError("--camera realsense has no ground truth: use --detector onnx --detector-model FILE")
        if self.camera is FlyCamera.REALSENSE and self.planner is FlyPlanner.FOLLOW:
            raise PpacapError("--planner follow reads the simulated actor: it needs --camera sim")
        if self.detector is DetectBackend.ONNX and self.detector_model is None:
            raise PpacapError("--detector onnx needs --detector-model FILE")
        if not self.min_altitude_m < self.max_altitude_m:
            raise PpacapError(f"--min-altitude {self.min_altitude_m} is not below --max-altitude {self.max_altitude_m}")


@dataclass
class FlightSummary:
    """What ``run_flight`` reports at the end (the recording holds the details)."""

    path: Path
    frames: int
    flight_s: float
    wall_s: float
    actor_in_view: float
    """Fraction of frames in which at least 1% of the image shows the actor (NaN without ground truth)."""
    min_distance_m: float
    """Closest horizontal approach of the drone to the true actor (NaN without ground truth)."""
    latency_p50_ms: float = 0.0
    """Live loop: median time from a frame to its setpoint (0 for the follow planner)."""
    latency_p99_ms: float = 0.0
    stopped_by: str = ""
    """The signal that ended the flight early (SIGINT, SIGTERM), or empty."""

    @property
    def realtime_factor(self) -> float:
        return self.flight_s / self.wall_s if self.wall_s > 0 else math.inf


class _Recorder:
    """Writes frames on one worker thread, in submission order.

    Ground shading, JPEG/PNG encoding, the depth noise and the writes overlap with posing and
    ray casting the next frame on the other core; at most ``max_pending`` frames wait, which
    bounds memory (and what a SIGKILL can lose beyond the open chunk).
    """

    def __init__(self, max_pending: int = 4) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ppacap-recorder")
        self._pending: deque[Future] = deque()
        self._max_pending = max_pending

    def __enter__(self) -> Self:
        return self

    def submit(self, function: Callable[..., object], *args: object) -> None:
        self._pending.append(self._pool.submit(function, *args))
        while len(self._pending) > self._max_pending:
            self._pending.popleft().result()

    def drain(self) -> None:
        """Wait for every submitted frame to be written (re-raising a worker's error)."""
        while self._pending:
            self._pending.popleft().result()

    def __exit__(self, *exc_info: object) -> None:
        try:
            self.drain()
        finally:
            self._pool.shutdown(wait=True, cancel_futures=True)


class _StopFlag:
    """Set by SIGINT or SIGTERM; the loop checks it between frames instead of being interrupted mid-write."""

    def __init__(self) -> None:
        self.signal_name = ""

    def is_set(self) -> bool:
        return bool(self.signal_name)


@contextmanager
def _stop_on_signals() -> Iterator[_StopFlag]:
    stop = _StopFlag()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum: int, _frame: Any) -> None:
        stop.signal_name = signal.Signals(signum).name

    previous = {signum: signal.signal(signum, handler) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


def live_loop(params: FlightParams) -> LiveLoop:
    """The live loop of a flight: its planner, the safety module's limits and the detector."""
    from ppacap.live.safety import SafetyParams
    from ppacap.planning.planners import Planner
    from ppacap.stages.perception import DetectParams
    from ppacap.stages.plan import ActorSource, PlanStageParams

    plan = PlanStageParams(
        planner=Planner(params.planner.value), objective=params.objective, actor=ActorSource.TRACK,
        safe_radius_m=params.safe_radius_m + PLAN_MARGIN_M, max_step_m=params.max_step_m, min_altitude_m=params.min_altitude_m,
        actor_height_m=params.actor_height_m, camera_preset=params.camera_preset,
    )  # fmt: skip
    fence = (-params.geofence_m, params.geofence_m)
    safety = SafetyParams(
        fence_x_m=fence, fence_y_m=fence, min_altitude_m=params.min_altitude_m, max_altitude_m=params.max_altitude_m,
        safe_radius_m=params.safe_radius_m, max_speed_mps=params.max_speed_mps, max_step_m=params.max_step_m,
        frame_timeout_s=params.frame_timeout_s,
    )  # fmt: skip
    detect = DetectParams(backend=params.detector, model=params.detector_model, seed=params.seed)
    return LiveLoop(plan=plan, safety=safety, detect=detect)


def _open_camera(params: FlightParams, *, realtime: bool) -> CameraBackend:
    if params.camera is FlyCamera.REALSENSE:
        from ppacap.backends.realsense import RealSenseCamera

        spec = params.camera_preset.spec()
        return RealSenseCamera(
            params.realsense_bag, serial=params.realsense_serial, width_px=spec.width_px, height_px=spec.height_px, rate_hz=spec.rate_hz
        )
    return SimCamera(
        params.camera_preset.spec(), scenario=params.scenario, duration_s=params.duration_s, speed_mps=params.speed_mps,
        shape=params.body_shape(), seed=params.seed, mesh_rate_hz=params.mesh_rate_hz,
        realtime=realtime or params.drone is FlyDrone.MAVLINK,
    )  # fmt: skip


def _open_mavlink(params: FlightParams) -> DroneBackend:
    from ppacap.backends.mavlink.link import MavlinkDrone, load_signing_key

    key = load_signing_key(params.signing_key) if params.signing_key is not None else None
    drone = MavlinkDrone(
        params.connect, signing_key=key, engage=params.engage, heartbeat_timeout_s=params.heartbeat_timeout_s,
        link_timeout_s=params.link_timeout_s,
    )  # fmt: skip
    try:
        drone.wait_for_position(params.heartbeat_timeout_s)
    except PpacapError:
        drone.close()
        raise
    return drone


def _sim_drone(params: FlightParams, camera: CameraBackend) -> DroneBackend:
    """The kinematic drone placed behind the simulated actor, camera settled on it."""
    if not isinstance(camera, SimCamera):
        raise PpacapError("the sim drone flies in the simulated world: it needs --camera sim")
    first = camera.first_frame().state
    start = follow_setpoint(first.xy_m, first.yaw_rad, 0.0, params.follow())
    drone = SimDrone(position_m=start.position_m, localization_sigma_m=params.localization_noise_m, seed=params.seed + 1)
    drone.send_setpoint(start)
    drone.advance(1e-3)  # settle yaw and gimbal on the actor before the first frame
    return drone


def run_flight(
    params: FlightParams,
    out: str | Path,
    *,
    realtime: bool = False,
    on_progress: Callable[[int, int | None], None] | None = None,
    on_notice: Callable[[str], None] | None = None,
    camera: CameraBackend | None = None,
) -> FlightSummary:
    """Fly with the backends ``params`` name and record everything into ``out``.

    The recording is opened first, so an unwritable ``out`` fails before any model loads or any
    vehicle is contacted; then the loop's models load, the vehicle is contacted, and only then
    does a real camera start streaming. ``on_notice`` hears about slow first-time work (building the
    body model's cache); ``camera`` replaces the camera backend (tests, custom sources).
    """
    params.check()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    config = params.model_dump_json()
    generator = (
        "ppacap fly (simulator)"
        if params.drone is FlyDrone.SIM and params.camera is FlyCamera.SIM
        else f"ppacap fly (drone {params.drone.value}, camera {params.camera.value})"
    )
    metadata = {"generator": generator, "params": config}
    with (
        RecordingWriter(out, compression=params.compression, metadata=metadata) as writer,
        _Recorder() as recorder,
        ExitStack() as backends,
    ):
        if camera is None and params.camera is FlyCamera.SIM and on_notice is not None and not anny_cache_ready():
            on_notice("first use of the anny body model on this machine: building its cache (a few minutes)")
        loop = live_loop(params) if params.planner is not FlyPlanner.FOLLOW else None
        if params.drone is FlyDrone.MAVLINK:
            drone = backends.enter_context(closing(_open_mavlink(params)))
            camera = backends.enter_context(closing(camera or _open_camera(params, realtime=realtime)))
        else:
            camera = backends.enter_context(closing(camera or _open_camera(params, realtime=realtime)))
            drone = backends.enter_context(closing(_sim_drone(params, camera)))
        with _stop_on_signals() as stop:  # before this, Ctrl-C interrupts (waiting for a vehicle, loading models)
            return _fly(params, out, writer, recorder, camera, drone, loop, stop, on_progress=on_progress)


def _log(stamp_ns: int, text: str, name: str = "ppacap.fly") -> Log:
    return Log(timestamp=Time.from_ns(stamp_ns), message=text, name=name)


def _fly(
    params: FlightParams,
    out: Path,
    writer: RecordingWriter,
    recorder: _Recorder,
    camera: CameraBackend,
    drone: DroneBackend,
    loop: LiveLoop | None,
    stop: _StopFlag,
    *,
    on_progress: Callable[[int, int | None], None] | None,
) -> FlightSummary:
    dt_s = 1.0 / camera.rate_hz
    total = camera.frame_count
    recorder.submit(writer.write, topics.LOG, _log(0, f"flight: {params.model_dump_json()}"))
    latencies: list[float] = []
    frames = in_view = 0
    min_distance = math.inf
    last_stamp_ns = 0
    wall_start = last_arrival = time.perf_counter()
    look_at: np.ndarray | None = None
    while not stop.is_set():
        try:
            stamp_ns = camera.wait(params.frame_timeout_s)
        except CameraEnded:
            break
        if stop.is_set():
            break
        if stamp_ns is None:  # on the camera's clock: the last frame's stamp plus the wait since it came
            _idle(loop, drone, writer, recorder, last_stamp_ns + int((time.perf_counter() - last_arrival) * 1e9))
            continue
        if params.planner is FlyPlanner.FOLLOW:
            if not isinstance(camera, SimCamera):
                raise PpacapError("--planner follow reads the simulated actor: it needs --camera sim")
            frame = camera.actor_frame
            setpoint = follow_setpoint(frame.state.xy_m, frame.state.yaw_rad, stamp_ns / 1e9, params.follow())
            look_at = setpoint.look_at_m
            if frames > 0:
                drone.send_setpoint(setpoint)
        if frames > 0:
            drone.advance(dt_s)
        world_from_camera = drone.world_from_camera()
        capture = camera.capture(world_from_camera)
        arrived = last_arrival = time.perf_counter()
        messages: list[tuple[str, Message]] = []  # recorded with the capture's own
        transforms = [
            Transform(drone.world_from_drone(), dst="world", src="drone").to_message(stamp_ns),
            Transform(drone_from_camera(drone.gimbal_pitch_rad), dst="drone", src="camera").to_message(stamp_ns),
        ]
        if capture.world_from_actor is not None:
            transforms.append(Transform(capture.world_from_actor, dst="world", src="actor").to_message(stamp_ns))
        messages += [(topics.TF, FrameTransforms(transforms=transforms)), (topics.DRONE_STATE, drone.state(stamp_ns))]
        if loop is not None:
            result = loop.step(
                Frame(stamp_ns, dict(capture.messages + messages)),
                current_m=world_from_camera[:3, 3],
                dt_s=dt_s,
                link_alive=drone.link_alive,
            )
            look_at = _command(drone, result, world_from_camera, look_at)
            latency = time.perf_counter() - arrived
            latencies.append(latency)
            messages += [(envelope.topic, envelope.message_as(Message)) for envelope in result.outputs]
            messages.append((topics.LOOP_STEP, step_message(stamp_ns, result, latency)))
        messages += [(topics.LOG, _log(stamp_ns, event, "ppacap.backends.mavlink")) for event in drone.events()]
        recorder.submit(capture.write, writer, messages)
        frames += 1
        last_stamp_ns = stamp_ns
        if capture.actor_fraction is not None:
            in_view += capture.actor_fraction >= 0.01
        if capture.actor_xy_m is not None:
            min_distance = min(min_distance, float(np.hypot(*(drone.position_m[:2] - capture.actor_xy_m))))
        if on_progress is not None:
            on_progress(frames, total)
    stopped_by = stop.signal_name
    if stopped_by:
        drone.hold()
        recorder.submit(writer.write, topics.LOG, _log(last_stamp_ns, f"{stopped_by}: holding and closing the recording"))
    p50, p99 = percentiles_ms(latencies)
    if loop is not None:
        summary = f"live loop ({params.planner.value}): frame to setpoint p50 {p50:.1f} ms, p99 {p99:.1f} ms over {len(latencies)} frames"
        recorder.submit(writer.write, topics.LOG, _log(last_stamp_ns, summary, "ppacap.live.loop"))
    recorder.drain()
    ground_truth = frames > 0 and math.isfinite(min_distance)
    return FlightSummary(
        path=out, frames=frames, flight_s=last_stamp_ns / 1e9, wall_s=time.perf_counter() - wall_start,
        actor_in_view=in_view / frames if ground_truth else math.nan, min_distance_m=min_distance if ground_truth else math.nan,
        latency_p50_ms=p50, latency_p99_ms=p99, stopped_by=stopped_by,
    )  # fmt: skip


def _command(drone: DroneBackend, result: StepResult, world_from_camera: np.ndarray, look_at: np.ndarray | None) -> np.ndarray | None:
    """Send the loop's decision: the checked setpoint (for the camera; the drone's centre is offset), a hold, or nothing."""
    if result.look_at_m is not None:
        look_at = result.look_at_m
    if result.action is Action.SILENT or result.setpoint_m is None:
        return look_at
    if look_at is None:  # no plan yet: nothing to aim at
        drone.hold()
        return look_at
    offset = world_from_camera[:3, 3] - drone.position_m  # the camera sits a few centimetres off the drone's centre
    drone.send_setpoint(Setpoint(position_m=result.setpoint_m - offset, look_at_m=look_at))
    return look_at


def _idle(loop: LiveLoop | None, drone: DroneBackend, writer: RecordingWriter, recorder: _Recorder, now_ns: int) -> None:
    """No frame arrived in time: the failsafe holds the drone once frames are overdue, and the turn is recorded."""
    if loop is None:
        return
    result = loop.idle(now_ns, link_alive=drone.link_alive)
    if result.action is Action.HOLD:
        drone.hold()
    recorder.submit(writer.write, topics.LOOP_STEP, step_message(now_ns, result, 0.0))
