"""The live loop on one camera frame: detect -> localize -> heading -> track -> plan -> safety.

Built from the same stage processors as the offline commands: each gets the frame (the
messages of one instant) and adds what it produces to it for the next. The safety module then
decides what the drone may be sent. The loop itself keeps only the last setpoint (for the safety
module's speed limit) and the last frame's time (for the frame-timeout failsafe).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ppacap import topics
from ppacap.geometry.camera import intrinsics
from ppacap.geometry.transforms import transform_from_pose
from ppacap.live.safety import Action, SafetyParams, Verdict, check_setpoint, failsafe, safe_hold
from ppacap.messages.foxglove import CameraCalibration, Vector3
from ppacap.messages.ppacap import ActorTrack, BoundingBox, LoopStep, PlanStatus, TrackStatus, ViewPlan
from ppacap.perception.localize import body_box
from ppacap.perception.track import TrackParams
from ppacap.pipeline.frames import Frame, frame_processor, world_from_camera
from ppacap.pipeline.stage import Envelope, Params
from ppacap.planning.planners import PLANNERS, ActorNeed, warm_up
from ppacap.stages import STAGES
from ppacap.stages.perception import DetectParams, DetectProcessor, HeadingParams, LocalizeParams
from ppacap.stages.plan import PlanStageParams

LIVE_CHAIN = ("detect", "localize", "heading", "track", "plan")
"""The stages run on every frame, in this order, by their names in ``ppacap.stages.STAGES``."""


@dataclass
class StepResult:
    """What one turn of the loop decided."""

    action: Action
    setpoint_m: np.ndarray | None
    """The camera position to command; None when nothing may be sent."""
    look_at_m: np.ndarray | None
    verdict: Verdict | None = None
    reasons: tuple[str, ...] = ()
    outputs: list[Envelope] = field(default_factory=list)
    """Everything the stages produced on this frame, for the recording."""


class LiveLoop:
    """The perception and planning processors, chained frame by frame."""

    def __init__(
        self,
        *,
        plan: PlanStageParams,
        safety: SafetyParams,
        detect: DetectParams | None = None,
        localize: LocalizeParams | None = None,
        heading: HeadingParams | None = None,
        track: TrackParams | None = None,
    ) -> None:
        self.safety = safety
        self._previous: np.ndarray | None = None
        self._last_frame_ns: int | None = None
        self._actor_m: np.ndarray | None = None  # the tracked actor's ground point (world), for the holds
        self._actor_velocity_mps: np.ndarray | None = None  # and its ground velocity
        given: dict[str, Params | None] = {"detect": detect, "localize": localize, "heading": heading, "track": track, "plan": plan}
        self.chain = [frame_processor(STAGES[name], given[name]) for name in LIVE_CHAIN]
        self._detector = next((p for p in self.chain if isinstance(p, DetectProcessor)), None)
        self._track: ActorTrack | None = None  # the previous turn's, whose prediction guides the detector
        self.plans_on_depth = ActorNeed.OBSERVED in PLANNERS[plan.planner].needs
        """The planner reads the frame's depth image, which a camera then makes on the loop's thread."""
        detect_needs = STAGES["detect"].needs
        self.detects_on_color = detect_needs is not None and topics.COLOR in detect_needs(detect or DetectParams())
        """The detector reads the frame's colour image, which a camera then makes on the loop's thread."""
        warm_up(plan)

    def step(self, frame: Frame, *, current_m: np.ndarray, dt_s: float, drone_fault: str = "") -> StepResult:
        """Run the chain on a complete frame and check the planned view (``current_m``: the camera's
        reported position; ``drone_fault``: why the vehicle may not be commanded, empty if it may)."""
        self._last_frame_ns = frame.stamp_ns
        if self._detector is not None:
            self._detector.set_prior(predicted_box(self._track, frame))
        outputs: list[Envelope] = []
        for processor in self.chain:
            for envelope in processor.on_frame(frame):
                frame.messages[envelope.topic] = envelope.message
                outputs.append(envelope)
        track = frame.get(topics.ACTOR_TRACK, ActorTrack)
        self._track = track
        if track is not None:
            state = dict(zip(track.state_names, track.state, strict=True))
            self._actor_m = np.array([state["x_m"], state["y_m"], 0.0])
            self._actor_velocity_mps = np.array([state["vx_mps"], state["vy_mps"], 0.0])
        action, why = failsafe(
            frame.stamp_ns, track_status=track.status if track is not None else None, last_frame_ns=frame.stamp_ns,
            drone_fault=drone_fault, params=self.safety,
        )  # fmt: skip
        if action is Action.SILENT:
            return StepResult(action, None, None, reasons=(why,), outputs=outputs)
        plan = frame.get(topics.VIEW_PLAN, ViewPlan)
        current = np.asarray(current_m, dtype=float)
        if action is Action.HOLD or track is None or plan is None or plan.status is PlanStatus.HOLD:
            reason = why or ("no plan" if plan is None else f"planner holds: {plan.reason}")
            return self._hold(current, _look_at(plan), (reason,), outputs)
        target = transform_from_pose(plan.target_pose)[:3, 3]
        checked = check_setpoint(
            target, current_m=current, previous_m=self._previous, actor_ground_m=self._actor_m, dt_s=dt_s, params=self.safety,
            actor_velocity_mps=self._actor_velocity_mps,
        )  # fmt: skip
        if checked.verdict is Verdict.HOLD:
            return self._hold(current, _look_at(plan), checked.reasons, outputs, verdict=checked.verdict)
        self._previous = checked.setpoint_m
        return StepResult(Action.FLY, checked.setpoint_m, _look_at(plan), checked.verdict, checked.reasons, outputs)

    def idle(self, now_ns: int, *, current_m: np.ndarray, drone_fault: str = "") -> StepResult:
        """A turn without a camera frame: silent while the vehicle may not be commanded, a hold once frames are overdue."""
        action, why = failsafe(
            now_ns, track_status=TrackStatus.TRACKING, last_frame_ns=self._last_frame_ns, drone_fault=drone_fault, params=self.safety
        )
        if action is Action.HOLD:
            return self._hold(np.asarray(current_m, dtype=float), None, (why,), [])
        return StepResult(action, None, None, reasons=(why or "waiting for a camera frame",))

    def hold_point(self, current_m: np.ndarray) -> np.ndarray | None:
        """Where a hold may put the camera now (outside the tracked actor's safety radius, inside the limits); None: nowhere."""
        return safe_hold(current_m, actor_ground_m=self._actor_m, params=self.safety, actor_velocity_mps=self._actor_velocity_mps)

    def _hold(
        self,
        current: np.ndarray,
        look_at: np.ndarray | None,
        reasons: tuple[str, ...],
        outputs: list[Envelope],
        verdict: Verdict | None = None,
    ) -> StepResult:
        point = self.hold_point(current)
        if point is None:
            return StepResult(Action.SILENT, None, None, verdict, (*reasons, "no hold point inside the limits: not commanding"), outputs)
        self._previous = point
        return StepResult(Action.HOLD, point, look_at, verdict, reasons, outputs)


def predicted_box(track: ActorTrack | None, frame: Frame) -> BoundingBox | None:
    """Where the track (not lost) puts the actor in this frame's image: its ground point moved on
    at its velocity to the frame's time, as a body-sized box through the camera; None without one."""
    calibration = frame.get(topics.CALIBRATION, CameraCalibration)
    pose = world_from_camera(frame)
    if track is None or track.status is TrackStatus.LOST or calibration is None or pose is None:
        return None
    state = dict(zip(track.state_names, track.state, strict=True))
    dt_s = (frame.stamp_ns - track.stamp_ns) / 1e9
    ground = np.array([state["x_m"] + state["vx_mps"] * dt_s, state["y_m"] + state["vy_mps"] * dt_s])
    return body_box(ground, intrinsics(calibration), pose, (calibration.width, calibration.height))


def _look_at(plan: ViewPlan | None) -> np.ndarray | None:
    return None if plan is None else np.array([plan.look_at.x, plan.look_at.y, plan.look_at.z])


def step_message(stamp_ns: int, result: StepResult, latency_s: float) -> LoopStep:
    """The recorded form of one turn."""
    point = result.setpoint_m if result.setpoint_m is not None else np.zeros(3)
    return LoopStep(
        stamp_ns=stamp_ns,
        latency_ms=1000.0 * latency_s,
        action=result.action.value,
        verdict=result.verdict.value if result.verdict is not None else "",
        reasons=list(result.reasons),
        setpoint=Vector3(x=float(point[0]), y=float(point[1]), z=float(point[2])),
    )


def percentiles_ms(latencies_s: list[float]) -> tuple[float, float]:
    """p50 and p99 of per-frame latencies, in ms."""
    if not latencies_s:
        return 0.0, 0.0
    p50, p99 = np.percentile(np.asarray(latencies_s) * 1000.0, [50, 99])
    return float(p50), float(p99)
