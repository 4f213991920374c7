"""``ppacap fly``: one flight loop over a drone backend and a camera backend, recorded to MCAP.

Each camera frame: the drone reports its pose, the camera delivers the frame seen from it, the
live loop (detect -> localize -> heading -> track -> plan -> safety, the offline stages'
processors) decides a setpoint, the drone is sent it, and everything goes to the recording on
a worker thread. Drone ``sim`` runs on the simulation clock (faster than real time unless
paced); drone ``mavlink`` flies a PX4 / ArduPilot vehicle on the wall clock. SIGINT and SIGTERM
stop the loop between frames: the drone holds and the recording is closed with its summary.
"""

from __future__ import annotations

import dataclasses
import functools
import gc
import math
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from contextlib import ExitStack, closing, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np

from ppacap import topics
from ppacap.artifacts.container import RecordingWriter
from ppacap.backends.camera import CameraBackend, CameraEnded
from ppacap.backends.drone import DroneBackend, Setpoint, drone_from_camera
from ppacap.errors import PpacapError
from ppacap.geometry.transforms import Transform
from ppacap.live.acquire import Acquisition
from ppacap.live.config import FlightParams, FlyPlanner
from ppacap.live.loop import LiveLoop, StepResult, percentiles_ms, step_message
from ppacap.live.safety import Action, SafetyParams, check_setpoint
from ppacap.messages import Message
from ppacap.messages.foxglove import FrameTransforms, Log, Time
from ppacap.pipeline.cache import partial_file, remove_stale_partials
from ppacap.pipeline.checks import MissingDirs, check_output
from ppacap.pipeline.frames import Frame
from ppacap.planning.follow import follow_setpoint
from ppacap.progress import ProgressCallback, report_progress
from ppacap.sim.body import anny_cache_ready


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
    startup_s: float = 0.0
    """From the start (``run_flight``'s ``started_s``, else its call) to the first frame's wait: not in ``wall_s``."""
    min_range_m: float = math.nan
    """Closest approach of the camera to the true actor's ground point, the distance R_safe bounds (NaN without ground truth)."""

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


class _Recording:
    """The recording, written under a temporary name beside ``out`` until it holds a frame (or the
    flight ends well): then it takes its name, replacing an older file only now, and is kept
    whatever happens next. A flight that fails before its first frame leaves nothing behind."""

    def __init__(self, partial: Path, out: Path) -> None:
        self._partial = partial
        self._out = out
        self._kept = False

    def keep(self) -> None:
        if not self._kept:
            os.replace(self._partial, self._out)
            self._kept = True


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


@contextmanager
def _timed(parts: dict[str, float], name: str) -> Iterator[None]:
    """Add the seconds the block takes to ``parts[name]``."""
    start_s = time.perf_counter()
    try:
        yield
    finally:
        parts[name] = parts.get(name, 0.0) + time.perf_counter() - start_s


def live_loop(params: FlightParams) -> LiveLoop:
    """The live loop of a flight: its planner under the safety module's limits, and the detector."""
    plan = params.plan.stage_params(params.safety, camera_preset=params.camera_preset)
    return LiveLoop(plan=plan, safety=params.safety, detect=params.detector)


def run_flight(
    params: FlightParams,
    out: str | Path,
    *,
    realtime: bool = False,
    on_progress: ProgressCallback | None = None,
    on_notice: Callable[[str], None] | None = None,
    camera: CameraBackend | None = None,
    dirs: MissingDirs = MissingDirs.CREATE,
    started_s: float | None = None,
) -> FlightSummary:
    """Fly with the backends ``params`` name and record everything into ``out``.

    The recording is opened first, so an unwritable ``out`` (or a missing directory, with
    ``MissingDirs.REFUSE``) fails before any model loads or any vehicle is contacted. It takes
    the name ``out`` with its first frame (``_Recording``): a flight that fails before one leaves
    no file and an older ``out`` untouched, one that fails later keeps its recording, closed.
    Then the loop's models load, the vehicle is contacted, and only then does a camera start
    streaming. ``on_notice`` hears about slow first-time work (building the body model's cache)
    and every link event (also recorded on /log: a lost link, an implausible position, another
    vehicle); ``camera`` replaces the camera backend (tests, custom sources). Once everything is
    open, ``on_notice`` hears what the start-up took, counted from ``started_s`` (a
    ``time.perf_counter()``: when the command began loading) or else from this call.
    """
    called_s = time.perf_counter()
    parts = {} if started_s is None else {"command": called_s - started_s}
    params.check()
    out = check_output(out, dirs=dirs)
    out.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_partials(out)
    config = params.model_dump_json()
    simulated = params.drone.in_simulation and params.camera.simulated
    generator = "ppacap fly (simulator)" if simulated else f"ppacap fly (drone {params.drone.kind}, camera {params.camera.kind})"
    metadata = {"generator": generator, "params": config}
    with (
        partial_file(out) as (partial, stream),
        RecordingWriter(stream, compression=params.compression, metadata=metadata) as writer,
        _Recorder() as recorder,
        ExitStack() as backends,
    ):
        camera_part = "simulator" if params.camera.simulated else "camera"
        loop = None  # the follow planner flies without it
        if params.plan.planner is not FlyPlanner.FOLLOW:
            with _timed(parts, "live loop"):
                loop = live_loop(params)
        realtime = realtime or not params.drone.in_simulation  # a real vehicle flies on the wall clock
        if params.drone.in_simulation:  # placed from the camera's actor truth
            with _timed(parts, camera_part):
                camera = backends.enter_context(closing(_open_camera(params, camera, realtime=realtime, on_notice=on_notice)))
                drone = backends.enter_context(closing(params.drone.open(params, camera)))
        else:  # contacted before a camera starts streaming (or the simulator's body model loads)
            with _timed(parts, "vehicle"):
                drone = backends.enter_context(closing(params.drone.open(params, None)))
            with _timed(parts, camera_part):
                camera = backends.enter_context(closing(_open_camera(params, camera, realtime=realtime, on_notice=on_notice)))
        startup_s = time.perf_counter() - (called_s if started_s is None else started_s)
        if on_notice is not None:
            on_notice(f"start-up {startup_s:.1f} s ({', '.join(f'{name} {seconds:.1f} s' for name, seconds in parts.items())})")
        recording = _Recording(partial, out)
        with _stop_on_signals() as stop, _gc_frozen():  # before this, Ctrl-C interrupts (waiting for a vehicle, loading models)
            summary = _fly(
                params, out, writer, recorder, camera, drone, loop, stop, recording, on_progress=on_progress, on_notice=on_notice
            )
        recording.keep()
    return dataclasses.replace(summary, startup_s=startup_s)


def _open_camera(
    params: FlightParams, given: CameraBackend | None, *, realtime: bool, on_notice: Callable[[str], None] | None
) -> CameraBackend:
    """The camera given, or the one ``params`` names; the simulator's first use on a machine builds
    the body model's cache (minutes), which ``on_notice`` hears about first."""
    if given is not None:
        return given
    if params.camera.simulated and on_notice is not None and not anny_cache_ready():
        on_notice("first use of the anny body model on this machine: building its cache (a few minutes)")
    return params.camera.open(params, realtime=realtime)


@contextmanager
def _gc_frozen() -> Iterator[None]:
    """Keep what start-up made (modules, models: about 540,000 objects) out of the garbage
    collector's full collections while flying: one such collection took 0.4 to 1 s of the
    loop's thread, a frame-to-setpoint spike; over what the flight makes, it takes milliseconds."""
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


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
    recording: _Recording,
    *,
    on_progress: ProgressCallback | None,
    on_notice: Callable[[str], None] | None,
) -> FlightSummary:
    dt_s = 1.0 / camera.rate_hz
    total = camera.frame_count
    recorder.submit(writer.write, topics.LOG, _log(0, f"flight: {params.model_dump_json()}"))
    latencies: list[float] = []
    frames = in_view = 0
    min_distance = min_range = math.inf
    last_stamp_ns = 0
    wall_start = last_arrival = time.perf_counter()
    look_at: np.ndarray | None = None
    acquisition = Acquisition(params.acquire, safety=params.safety)
    follower = _Follower(params.safety)
    while not stop.is_set():
        try:
            stamp_ns = camera.wait(params.safety.frame_timeout_s)
        except CameraEnded:
            break
        if stop.is_set():
            break
        if stamp_ns is None:  # on the camera's clock: the last frame's stamp plus the wait since it came
            _idle(loop, drone, writer, recorder, last_stamp_ns + int((time.perf_counter() - last_arrival) * 1e9))
            _events(drone, recorder, writer, last_stamp_ns, on_notice)
            continue
        if params.plan.planner is FlyPlanner.FOLLOW:
            actor = camera.actor_truth()
            if actor is None:
                raise PpacapError("--planner follow reads the simulated actor: it needs --camera sim")
            setpoint = follower.checked(actor.xy_m, follow_setpoint(actor.xy_m, actor.yaw_rad, stamp_ns / 1e9, params.follow), drone, dt_s)
            look_at = setpoint.look_at_m
            if frames > 0:
                drone.send_setpoint(setpoint)
        if frames > 0:
            drone.advance(dt_s)
        world_from_camera = drone.world_from_camera()
        capture = camera.capture(world_from_camera)
        # a detector's colour image is made before the clock starts, as a real camera delivers it with the frame
        color = [(topics.COLOR, capture.color())] if loop is not None and loop.detects_on_color and capture.color is not None else []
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
            depth = [(topics.DEPTH, capture.depth())] if loop.plans_on_depth and capture.depth is not None else []
            result = loop.step(
                Frame(stamp_ns, dict(capture.messages + messages + depth + color)),
                current_m=world_from_camera[:3, 3],
                dt_s=dt_s,
                drone_fault=drone.fault,
            )
            turn = acquisition.step(
                stamp_ns, result, world_from_drone=drone.world_from_drone(), world_from_camera=world_from_camera, dt_s=dt_s
            )
            result = turn.result
            if turn.setpoint is not None:
                drone.send_setpoint(turn.setpoint)
                look_at = turn.setpoint.look_at_m
            else:
                look_at = _command(drone, result, world_from_camera, look_at)
            latency = time.perf_counter() - arrived
            for notice in turn.notices:
                messages.append((topics.LOG, _log(stamp_ns, notice, "ppacap.live.acquire")))
                if on_notice is not None:
                    on_notice(notice)
            latencies.append(latency)
            messages += [(envelope.topic, envelope.message_as(Message)) for envelope in result.outputs]
            messages.append((topics.LOOP_STEP, step_message(stamp_ns, result, latency)))
        recorder.submit(functools.partial(capture.write, depth_codec=params.depth_codec), writer, messages)
        recording.keep()
        _events(drone, recorder, writer, stamp_ns, on_notice)
        frames += 1
        last_stamp_ns = stamp_ns
        if capture.actor_fraction is not None:
            in_view += capture.actor_fraction >= 0.01
        if capture.actor_xy_m is not None:
            min_distance = min(min_distance, float(np.hypot(*(drone.position_m[:2] - capture.actor_xy_m))))
            actor_ground_m = np.array([*capture.actor_xy_m, 0.0])
            min_range = min(min_range, float(np.linalg.norm(drone.world_from_camera()[:3, 3] - actor_ground_m)))
        report_progress(on_progress, frames, total, "frames")
    stopped_by = stop.signal_name
    if stopped_by:
        current = drone.world_from_camera()[:3, 3]
        point = loop.hold_point(current) if loop is not None else current
        if point is not None:
            drone.hold(point - (current - drone.position_m))
        recorder.submit(writer.write, topics.LOG, _log(last_stamp_ns, f"{stopped_by}: holding and closing the recording"))
    p50, p99 = percentiles_ms(latencies)
    if loop is not None:
        summary = (
            f"live loop ({params.plan.planner.value}): frame to setpoint p50 {p50:.1f} ms, p99 {p99:.1f} ms over {len(latencies)} frames"
        )
        recorder.submit(writer.write, topics.LOG, _log(last_stamp_ns, summary, "ppacap.live.loop"))
    recorder.drain()
    ground_truth = frames > 0 and math.isfinite(min_distance)
    return FlightSummary(
        path=out, frames=frames, flight_s=last_stamp_ns / 1e9, wall_s=time.perf_counter() - wall_start,
        actor_in_view=in_view / frames if ground_truth else math.nan, min_distance_m=min_distance if ground_truth else math.nan,
        latency_p50_ms=p50, latency_p99_ms=p99, stopped_by=stopped_by, min_range_m=min_range if ground_truth else math.nan,
    )  # fmt: skip


@dataclass
class _Follower:
    """The follow planner's setpoints through the safety module, as the loop's go: against the
    true actor's ground point and its velocity (differenced from frame to frame)."""

    safety: SafetyParams
    previous_m: np.ndarray | None = None
    """The last checked camera setpoint."""
    actor_xy_m: np.ndarray | None = None

    def checked(self, actor_xy_m: np.ndarray, planned: Setpoint, drone: DroneBackend, dt_s: float) -> Setpoint:
        """The planned drone setpoint, moved (or held) where the camera keeps every limit."""
        offset = drone.world_from_camera()[:3, 3] - drone.position_m  # the camera sits a few centimetres off the drone's centre
        velocity = None if self.actor_xy_m is None else np.array([*(actor_xy_m - self.actor_xy_m) / dt_s, 0.0])
        self.actor_xy_m = np.asarray(actor_xy_m, dtype=float)
        result = check_setpoint(
            planned.position_m + offset, current_m=drone.position_m + offset, previous_m=self.previous_m,
            actor_ground_m=np.array([*actor_xy_m, 0.0]), dt_s=dt_s, params=self.safety, actor_velocity_mps=velocity,
        )  # fmt: skip
        self.previous_m = result.setpoint_m
        return Setpoint(position_m=result.setpoint_m - offset, look_at_m=planned.look_at_m)


def _command(drone: DroneBackend, result: StepResult, world_from_camera: np.ndarray, look_at: np.ndarray | None) -> np.ndarray | None:
    """Send the loop's decision: the checked setpoint (for the camera; the drone's centre is offset), a hold, or nothing."""
    if result.look_at_m is not None:
        look_at = result.look_at_m
    if result.action is Action.SILENT or result.setpoint_m is None:
        return look_at
    offset = world_from_camera[:3, 3] - drone.position_m  # the camera sits a few centimetres off the drone's centre
    if look_at is None:  # no plan yet: nothing to aim at
        drone.hold(result.setpoint_m - offset)
        return look_at
    drone.send_setpoint(Setpoint(position_m=result.setpoint_m - offset, look_at_m=look_at))
    return look_at


def _idle(loop: LiveLoop | None, drone: DroneBackend, writer: RecordingWriter, recorder: _Recorder, now_ns: int) -> None:
    """No frame arrived in time: the failsafe holds the drone once frames are overdue, and the turn is recorded."""
    if loop is None:
        return
    world_from_camera = drone.world_from_camera()
    result = loop.idle(now_ns, current_m=world_from_camera[:3, 3], drone_fault=drone.fault)
    if result.action is Action.HOLD and result.setpoint_m is not None:
        drone.hold(result.setpoint_m - (world_from_camera[:3, 3] - drone.position_m))
    recorder.submit(writer.write, topics.LOOP_STEP, step_message(now_ns, result, 0.0))


def _events(
    drone: DroneBackend, recorder: _Recorder, writer: RecordingWriter, stamp_ns: int, on_notice: Callable[[str], None] | None
) -> None:
    """The drone's link events since the last call: to the recording's /log and to the terminal."""
    for event in drone.events():
        recorder.submit(writer.write, topics.LOG, _log(stamp_ns, event, "ppacap.backends.mavlink"))
        if on_notice is not None:
            on_notice(f"vehicle: {event}")
