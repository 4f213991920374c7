"""A simulated flight: the walking actor, the drone following it, every frame rendered and recorded.

The loop runs on the simulation clock (faster than real time unless paced): each camera frame
the follow controller sends a setpoint, the drone integrates towards it, the camera renders the
actor from the drone's true pose, and the frame is written with the foundation's topics.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from enum import Enum
from pathlib import Path

import cv2
import numpy as np
from pydantic import Field

from ppacap import topics
from ppacap.artifact import Compression, RecordingWriter
from ppacap.live import percentiles_ms
from ppacap.images import color_message, depth_message
from ppacap.messages.foxglove import (
    Color,
    CompressedImage,
    FrameTransforms,
    Log,
    Point3,
    SceneEntity,
    SceneUpdate,
    Time,
    TriangleListPrimitive,
)
from ppacap.messages import Message
from ppacap.sim.actor import Actor, ActorFrame
from ppacap.sim.body import POSE_BATCH, BodyModel, BodyShape, body_model
from ppacap.sim.camera import ActorLayer, CameraPreset, CameraSpec, NoiseSampler, compose, render_actor
from ppacap.sim.drone import DroneLimits, Setpoint, SimDrone, drone_from_camera
from ppacap.sim.path import ActorPath, Scenario
from ppacap.stage import Params
from ppacap.transforms import Transform, ns_from_seconds

LOOK_AT_HEIGHT_M = 1.0
"""The follow controller aims the camera at this height above the actor's root (the torso)."""


class FlyPlanner(str, Enum):
    """Who moves the drone: the scripted follow behaviour or the live loop with a planner."""

    FOLLOW = "follow"
    NONE = "none"
    GREEDY = "greedy"
    PPA_CUBOID = "ppa-cuboid"


PLAN_MARGIN_M = 0.5
"""The planner keeps this much more than the safety radius, so tracking error stays outside it."""


class FlightParams(Params):
    """Everything that defines a simulated flight; the same model makes ``ppacap fly``'s options."""

    duration_s: float = Field(10.0, gt=0.0, le=3600.0, description="Simulated flight time")
    scenario: Scenario = Field(Scenario.LINE, description="Actor path: line, circle, waypoints or stop-and-turn")
    seed: int = Field(0, ge=0, description="Seed of every random process (path, noise, textures)")
    camera_preset: CameraPreset = Field(CameraPreset.D435, description="d435 (640x480), d435-424x240 (both with stereo depth noise) or paper (1920x1080, exact depth)")
    speed_mps: float = Field(1.0, ge=0.0, le=1.5, description="Actor walking speed")
    follow_distance_m: float = Field(4.0, gt=0.5, description="Horizontal distance kept from the actor")
    follow_height_m: float = Field(2.0, gt=0.3, description="Drone altitude while following")
    orbit_rate_radps: float = Field(0.15, description="Angular rate at which the drone circles the actor while following")
    localization_noise_m: float = Field(0.0, ge=0.0, description="Std. dev. of the noise on the reported drone position")
    mesh_rate_hz: float = Field(1.0, ge=0.0, description="Rate of the actor mesh preview (foxglove.SceneUpdate); 0: none")
    body_gender: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: 0 female, 1 male")
    body_age: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: age")
    body_muscle: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: muscle")
    body_weight: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: weight")
    body_height: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: height")
    body_proportions: float = Field(0.5, ge=0.0, le=1.0, description="anny phenotype: proportions")
    compression: Compression = Field(Compression.NONE, description="Chunk compression (none is cheapest while recording)")
    planner: FlyPlanner = Field(FlyPlanner.FOLLOW, description="follow (scripted) or a planner run by the live loop: none, greedy, ppa-cuboid")
    safe_radius_m: float = Field(3.5, gt=0.0, description="Live loop: the safety module's radius around the tracked actor (the planner keeps 0.5 m more)")

    def body_shape(self) -> BodyShape:
        return BodyShape(
            gender=self.body_gender,
            age=self.body_age,
            muscle=self.body_muscle,
            weight=self.body_weight,
            height=self.body_height,
            proportions=self.body_proportions,
        )


@dataclass
class FlightSummary:
    path: Path
    frames: int
    sim_duration_s: float
    wall_s: float
    actor_in_view: float
    """Fraction of frames in which at least 1% of the image shows the actor."""
    min_distance_m: float
    """Closest horizontal approach of the drone to the actor."""
    latency_p50_ms: float = 0.0
    """Live loop: median time from a frame to its setpoint (0 for the follow behaviour)."""
    latency_p99_ms: float = 0.0

    @property
    def realtime_factor(self) -> float:
        return self.sim_duration_s / self.wall_s if self.wall_s > 0 else math.inf


def follow_setpoint(frame: ActorFrame, time_s: float, params: FlightParams) -> Setpoint:
    """The fixed follow/orbit behaviour: behind the actor, slowly circling, camera on the torso."""
    state = frame.state
    bearing = state.yaw_rad + math.pi + params.orbit_rate_radps * time_s
    offset = params.follow_distance_m * np.array([math.cos(bearing), math.sin(bearing)])
    target_xy = state.xy_m + offset
    look_at = np.array([state.xy_m[0], state.xy_m[1], LOOK_AT_HEIGHT_M])
    return Setpoint(position_m=np.array([target_xy[0], target_xy[1], params.follow_height_m]), look_at_m=look_at)


def _live_loop(params: FlightParams, spec: CameraSpec):
    from ppacap.live import LiveLoop
    from ppacap.planning.planners import Planner
    from ppacap.safety import SafetyParams
    from ppacap.stages.perception import DetectParams
    from ppacap.stages.plan import ActorSource, PlanStageParams

    limits = DroneLimits()
    plan = PlanStageParams(
        planner=Planner(params.planner.value), actor=ActorSource.TRACK, safe_radius_m=params.safe_radius_m + PLAN_MARGIN_M,
        min_altitude_m=1.0, camera_preset=params.camera_preset,
    )  # fmt: skip
    safety = SafetyParams(
        fence_x_m=(limits.min_position_m[0], limits.max_position_m[0]), fence_y_m=(limits.min_position_m[1], limits.max_position_m[1]),
        min_altitude_m=1.0, max_altitude_m=limits.max_position_m[2], safe_radius_m=params.safe_radius_m,
        max_speed_mps=limits.max_speed_mps, max_step_m=1.0, frame_timeout_s=2.0 / spec.rate_hz,
    )  # fmt: skip
    return LiveLoop(plan=plan, safety=safety, detect=DetectParams(seed=params.seed))


def _live_step(loop, drone: SimDrone, spec: CameraSpec, frame: ActorFrame, layer: ActorLayer, world_from_camera: np.ndarray,
               messages: list[tuple[str, Message]], look_at: np.ndarray, arrived: float, latencies: list[float]) -> np.ndarray:  # fmt: skip
    """One turn of the live loop on a simulated frame: perception, planning, safety, setpoint."""
    from ppacap.frames import Frame
    from ppacap.live import step_message
    from ppacap.safety import Action

    mask = np.zeros((spec.height_px, spec.width_px), dtype=bool)
    mask[layer.rows, layer.cols] = layer.seen
    live = Frame(frame.stamp_ns, {topic: message for topic, message in messages})
    live.messages[topics.MASK] = _mask_message(mask, frame.stamp_ns)
    camera_m = world_from_camera[:3, 3]
    result = loop.step(live, current_m=camera_m, dt_s=1.0 / spec.rate_hz)
    if result.look_at_m is not None:
        look_at = result.look_at_m
    if result.action is not Action.SILENT and result.setpoint_m is not None:
        offset = camera_m - drone.position_m  # the camera sits a few centimetres off the drone's centre
        drone.send_setpoint(Setpoint(position_m=result.setpoint_m - offset, look_at_m=look_at))
    latency = time.perf_counter() - arrived
    latencies.append(latency)
    messages += [(envelope.topic, envelope.message) for envelope in result.outputs]
    messages.append((topics.LOOP_STEP, step_message(frame.stamp_ns, result, latency)))
    return look_at


def _mask_message(mask: np.ndarray, stamp_ns: int) -> CompressedImage:
    ok, png = cv2.imencode(".png", mask.astype(np.uint8) * 255)
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return CompressedImage(timestamp=Time.from_ns(stamp_ns), frame_id="camera", data=png.tobytes(), format="png")


def _mesh_message(frame: ActorFrame, body: BodyModel) -> SceneUpdate:
    vertices = frame.vertices_m[body.preview_vertex_index]
    colors = body.vertex_colors[body.preview_vertex_index] / 255.0
    primitive = TriangleListPrimitive(
        points=[Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in vertices],
        colors=[Color(r=float(r), g=float(g), b=float(b), a=1.0) for r, g, b in colors],
        indices=body.preview_triangles.ravel().tolist(),
    )
    entity = SceneEntity(timestamp=Time.from_ns(frame.stamp_ns), frame_id="world", id="actor", triangles=[primitive])
    return SceneUpdate(entities=[entity])


class _Recorder:
    """Encodes and writes frames on one worker thread, in submission order.

    Ground shading, JPEG/PNG encoding, the depth noise and the writes overlap with posing and
    ray casting the next frame on the other core; at most ``max_pending`` frames wait, which
    bounds memory.
    """

    def __init__(self, max_pending: int = 4) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="ppacap-recorder")
        self._pending: deque[Future] = deque()
        self._max_pending = max_pending

    def __enter__(self) -> _Recorder:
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


def _record_frame(
    writer: RecordingWriter,
    spec: CameraSpec,
    noise: NoiseSampler | None,
    stamp_ns: int,
    world_from_camera: np.ndarray,
    layer: ActorLayer,
    rays: np.ndarray,
    messages: list[tuple[str, Message]],
) -> None:
    """Compose the view, add sensor noise, encode the images and write one frame (worker thread)."""
    view = compose(spec, world_from_camera, layer, rays_camera=rays)
    depth = view.depth_m if noise is None else noise.apply(view.depth_m, spec.focal_px)
    writer.write(topics.COLOR, color_message(view.color, stamp_ns=stamp_ns, frame_id="camera"))
    writer.write(topics.DEPTH, depth_message(depth, stamp_ns=stamp_ns, frame_id="camera"))
    writer.write(topics.MASK, _mask_message(view.mask, stamp_ns))
    for topic, message in messages:
        writer.write(topic, message, stamp_ns=stamp_ns)


def simulate_flight(
    params: FlightParams,
    out: str | Path,
    *,
    realtime: bool = False,
    on_progress: Callable[[int, int], None] | None = None,
) -> FlightSummary:
    """Fly, render and record ``params.duration_s`` of simulated flight into ``out``.

    The recording is opened first, so an unwritable ``out`` fails before the model loads.
    """
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    config = params.model_dump_json()
    metadata = {"generator": "ppacap fly (simulator)", "params": config}
    with RecordingWriter(out, compression=params.compression, metadata=metadata) as writer, _Recorder() as recorder:
        return _fly(params, out, writer, recorder, config, realtime=realtime, on_progress=on_progress)


def _fly(
    params: FlightParams,
    out: Path,
    writer: RecordingWriter,
    recorder: _Recorder,
    config: str,
    *,
    realtime: bool,
    on_progress: Callable[[int, int], None] | None,
) -> FlightSummary:
    spec = params.camera_preset.spec()
    noise = None if spec.noise is None else NoiseSampler(spec.noise, (spec.height_px, spec.width_px), params.seed)
    shape = params.body_shape()
    body = body_model(shape, color_seed=params.seed)
    path = ActorPath.build(
        params.scenario, duration_s=params.duration_s, speed_mps=params.speed_mps, seed=params.seed, leg_length_m=body.leg_length_m
    )
    actor = Actor(path, body)
    count = int(math.floor(params.duration_s * spec.rate_hz)) + 1
    stamps = [ns_from_seconds(i / spec.rate_hz) for i in range(count)]
    first = actor.frames(stamps[:1])[0]
    start = follow_setpoint(first, 0.0, params)
    drone = SimDrone(position_m=start.position_m, localization_sigma_m=params.localization_noise_m, seed=params.seed + 1)
    drone.send_setpoint(start)
    drone.advance(1e-3)  # settle yaw and gimbal on the actor before the first frame
    rays = spec.rays_camera()
    mesh_period = round(spec.rate_hz / params.mesh_rate_hz) if params.mesh_rate_hz > 0 else 0
    in_view, min_distance = 0, math.inf
    wall_start = time.perf_counter()
    recorder.submit(writer.write, topics.LOG, Log(message=f"simulated flight: {config}", name="ppacap.sim"))
    loop = _live_loop(params, spec) if params.planner is not FlyPlanner.FOLLOW else None
    latencies: list[float] = []
    look_at = start.look_at_m
    for batch_start in range(0, count, POSE_BATCH):
        frames = actor.frames(stamps[batch_start : batch_start + POSE_BATCH])
        for index, frame in enumerate(frames, start=batch_start):
            stamp_ns = frame.stamp_ns
            time_s = stamp_ns / 1e9
            if index > 0:
                if loop is None:
                    drone.send_setpoint(follow_setpoint(frame, time_s, params))
                drone.advance(1.0 / spec.rate_hz)
            world_from_camera = drone.world_from_camera()
            layer = render_actor(spec, world_from_camera, frame.vertices_m, body.triangles, body.vertex_colors, rays_camera=rays)
            arrived = time.perf_counter()
            messages: list[tuple[str, Message]] = [(topics.CALIBRATION, spec.calibration(stamp_ns))]
            transforms = [
                Transform(drone.world_from_drone(), dst="world", src="drone").to_message(stamp_ns),
                Transform(drone_from_camera(drone.gimbal_pitch_rad), dst="drone", src="camera").to_message(stamp_ns),
                Transform(frame.world_from_actor, dst="world", src="actor").to_message(stamp_ns),
            ]
            messages += [
                (topics.TF, FrameTransforms(transforms=transforms)),
                (topics.DRONE_STATE, drone.state(stamp_ns)),
                (topics.ACTOR_TRUTH, frame.truth(shape)),
            ]
            if loop is not None:
                look_at = _live_step(loop, drone, spec, frame, layer, world_from_camera, messages, look_at, arrived, latencies)
            if mesh_period and index % mesh_period == 0:
                messages.append((topics.ACTOR_MESH, _mesh_message(frame, body)))
            recorder.submit(_record_frame, writer, spec, noise, stamp_ns, world_from_camera, layer, rays, messages)
            in_view += layer.pixels >= 0.01 * spec.width_px * spec.height_px
            min_distance = min(min_distance, float(np.hypot(*(drone.position_m[:2] - frame.state.xy_m))))
            if realtime:
                delay = wall_start + time_s - time.perf_counter()
                if delay > 0:
                    time.sleep(delay)
            if on_progress is not None:
                on_progress(index + 1, count)
    p50, p99 = percentiles_ms(latencies)
    if loop is not None:
        summary = f"live loop ({params.planner.value}): frame to setpoint p50 {p50:.1f} ms, p99 {p99:.1f} ms over {len(latencies)} frames"
        recorder.submit(writer.write, topics.LOG, Log(timestamp=Time.from_ns(stamps[-1]), message=summary, name="ppacap.live"))
    recorder.drain()
    return FlightSummary(
        path=out,
        frames=count,
        sim_duration_s=(count - 1) / spec.rate_hz,
        wall_s=time.perf_counter() - wall_start,
        actor_in_view=in_view / count,
        min_distance_m=min_distance,
        latency_p50_ms=p50,
        latency_p99_ms=p99,
    )
