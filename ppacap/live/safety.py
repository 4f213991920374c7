"""The safety module between the planner and the drone: setpoint limits and failsafes.

``check_setpoint`` turns a planned camera position into one the drone may fly to: inside the
geofence box, between the altitude limits, outside the actor's safety radius (around the actor's
ground point and where it walks next, ``ActorKeepOut``) and within the step and speed limits, clamped where it can be and replaced by a hold where it cannot, with the
reasons. ``failsafe`` decides from the loop's health (track status, camera frames, the link)
whether setpoints may be sent at all. Both are pure functions of their inputs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from pydantic import Field, model_validator

from ppacap.backends.limits import VehicleLimits
from ppacap.messages.ppacap import TrackStatus
from ppacap.pipeline.stage import Params

_SLACK = 1e-9


class SafetyParams(Params):
    """Limits of the safety module (world frame, docs/conventions.md)."""

    geofence_m: float = Field(100.0, gt=0.0, description="Geofence: a square of this half-width around the world origin")
    min_altitude_m: float = Field(1.0, ge=0.0, description="Lowest allowed setpoint altitude")
    max_altitude_m: float = Field(20.0, gt=0.0, description="Highest allowed setpoint altitude")
    safe_radius_m: float = Field(3.5, gt=0.0, description="Safety radius: smallest allowed distance to the tracked actor's ground point")
    lookahead_s: float = Field(
        1.0,
        ge=0.0,
        le=5.0,
        description="The safety radius also holds around where the tracked actor walks in this time at its tracked velocity, "
        "so the drone gives way before the actor reaches it",
    )
    max_speed_mps: float = Field(
        3.0,
        gt=0.0,
        le=15.0,
        description="Fastest allowed motion of the setpoint (distance between successive setpoints over their interval)",
    )
    max_step_m: float = Field(
        1.0, gt=0.0, le=5.0, description="Farthest allowed setpoint from the drone's position (T, also the planner's longest move)"
    )
    frame_timeout_s: float = Field(0.5, gt=0.0, description="Hold when no camera frame arrived for this long")
    max_vehicle_speed_mps: float = Field(
        25.0, gt=0.0, description="A reported vehicle position that moved faster than this is implausible: stop commanding"
    )

    def vehicle_limits(self) -> VehicleLimits:
        """The limits a drone backend enforces itself on what it sends and on what the vehicle reports."""
        return VehicleLimits(
            geofence_m=self.geofence_m, min_altitude_m=self.min_altitude_m, max_altitude_m=self.max_altitude_m,
            max_vehicle_speed_mps=self.max_vehicle_speed_mps, max_speed_mps=self.max_speed_mps,
        )  # fmt: skip

    @model_validator(mode="after")
    def _ordered(self) -> SafetyParams:
        if not self.min_altitude_m < self.max_altitude_m:
            raise ValueError(f"min_altitude_m {self.min_altitude_m} is not below max_altitude_m {self.max_altitude_m}")
        return self


class Verdict(str, Enum):
    PASS = "pass"
    """The setpoint was safe as planned."""
    CLAMPED = "clamped"
    """The setpoint was moved to the nearest allowed point (see reasons)."""
    HOLD = "hold"
    """No allowed point was found: the drone holds its position (see reasons)."""


@dataclass(frozen=True)
class SafetyResult:
    setpoint_m: np.ndarray
    verdict: Verdict
    reasons: tuple[str, ...] = field(default_factory=tuple)


@dataclass(frozen=True)
class ActorKeepOut:
    """Where the camera may not be: within ``radius_m`` of the actor's ground path over the
    lookahead, the segment from its ground point to where its velocity takes it (world, m; a
    capsule, which is a sphere for a standing actor)."""

    start_m: np.ndarray
    """(3,) the tracked ground point now."""
    end_m: np.ndarray
    """(3,) the ground point after the lookahead at the tracked velocity."""
    radius_m: float

    @classmethod
    def of(cls, actor_ground_m: np.ndarray, *, velocity_mps: np.ndarray | None, params: SafetyParams) -> ActorKeepOut:
        start = np.asarray(actor_ground_m, dtype=float)
        velocity = np.zeros(3) if velocity_mps is None else np.asarray(velocity_mps, dtype=float)
        return cls(start, start + velocity * params.lookahead_s, params.safe_radius_m)

    def nearest_m(self, q: np.ndarray) -> np.ndarray:
        """(3,) the point of the actor's path nearest to ``q``."""
        path = self.end_m - self.start_m
        length2 = float(path @ path)
        t = 0.0 if length2 < 1e-12 else float(np.clip((q - self.start_m) @ path / length2, 0.0, 1.0))
        return self.start_m + t * path

    def distance_m(self, q: np.ndarray) -> float:
        return float(np.linalg.norm(q - self.nearest_m(q)))

    def push_out(self, q: np.ndarray) -> np.ndarray:
        """``q`` moved straight away from the nearest path point onto the boundary (straight up from it when on it)."""
        e = q - self.nearest_m(q)
        distance = np.linalg.norm(e)
        return self.nearest_m(q) + (e / distance if distance > 0 else np.array([0.0, 0.0, 1.0])) * self.radius_m


def violations(
    q: np.ndarray,
    *,
    current_m: np.ndarray,
    previous_m: np.ndarray | None,
    keep_out: ActorKeepOut | None,
    dt_s: float,
    params: SafetyParams,
) -> list[str]:
    """The limits a setpoint breaks, by name (empty when it is safe)."""
    out = []
    if not params.vehicle_limits().contains(q):
        out.append("geofence or altitude")
    if keep_out is not None and keep_out.distance_m(q) < keep_out.radius_m - _SLACK:
        out.append("safety radius")
    if np.linalg.norm(q - current_m) > params.max_step_m + _SLACK:
        out.append("step")
    if previous_m is not None and np.linalg.norm(q - previous_m) > params.max_speed_mps * dt_s + _SLACK:
        out.append("speed")
    return out


def check_setpoint(
    target_m: np.ndarray,
    *,
    current_m: np.ndarray,
    actor_ground_m: np.ndarray | None,
    dt_s: float,
    params: SafetyParams,
    previous_m: np.ndarray | None = None,
    actor_velocity_mps: np.ndarray | None = None,
) -> SafetyResult:
    """The setpoint to send for a planned target, given the drone's position, the previous
    setpoint (sent ``dt_s`` ago; None for the first), the actor's ground point and its velocity.

    Clamping order: the step (towards the target, at most max_step from the drone), the speed
    (at most max_speed * dt from the previous setpoint), the geofence and altitude box, then the
    safety radius around the actor's path over the lookahead (``ActorKeepOut``, straight out).
    A drone already inside it is sent horizontally out of it instead, within the step. If the
    result still breaks a limit, the drone holds.
    """
    current = np.asarray(current_m, dtype=float)
    target = np.asarray(target_m, dtype=float)
    actor = None if actor_ground_m is None else np.asarray(actor_ground_m, dtype=float)
    if not (np.all(np.isfinite(target)) and np.all(np.isfinite(current)) and math.isfinite(dt_s)):
        return SafetyResult(current if np.all(np.isfinite(current)) else np.zeros(3), Verdict.HOLD, ("non-finite setpoint or state",))
    velocity = None if actor_velocity_mps is None else np.asarray(actor_velocity_mps, dtype=float)
    if actor is not None and not (np.all(np.isfinite(actor)) and (velocity is None or np.all(np.isfinite(velocity)))):
        return SafetyResult(current, Verdict.HOLD, ("non-finite actor position",))
    keep_out = None if actor is None else ActorKeepOut.of(actor, velocity_mps=velocity, params=params)
    reach = params.max_step_m
    previous = None if previous_m is None else np.asarray(previous_m, dtype=float)
    reasons: list[str] = []
    inside = keep_out is not None and keep_out.distance_m(current) < keep_out.radius_m
    if keep_out is not None and inside:
        target = _out_of_radius(current, keep_out, reach)
        reasons.append("inside the safety radius: moving out")
    q = target.copy()
    step = q - current
    if np.linalg.norm(step) > reach:
        q = current + step * (reach / np.linalg.norm(step))
        reasons.append("step limit")
    if previous is not None and np.all(np.isfinite(previous)):
        change = q - previous
        allowed = params.max_speed_mps * max(dt_s, 0.0)
        if np.linalg.norm(change) > allowed:
            q = previous + change * (allowed / np.linalg.norm(change))
            reasons.append("speed limit")
    clamped = np.array(
        [
            np.clip(q[0], -params.geofence_m, params.geofence_m),
            np.clip(q[1], -params.geofence_m, params.geofence_m),
            np.clip(q[2], params.min_altitude_m, params.max_altitude_m),
        ]
    )
    if not np.array_equal(clamped, q):
        q = clamped
        reasons.append("geofence or altitude limit")
    if keep_out is not None and not inside and keep_out.distance_m(q) < keep_out.radius_m:
        q = keep_out.push_out(q)
        reasons.append("safety radius")
    broken = violations(q, current_m=current, previous_m=previous, keep_out=keep_out, dt_s=dt_s, params=params)
    if keep_out is not None and inside and "safety radius" in broken and keep_out.distance_m(q) >= keep_out.distance_m(current):
        broken.remove("safety radius")  # recovering: moving out is what is allowed
    if broken:
        return SafetyResult(current.copy(), Verdict.HOLD, (*reasons, f"no safe setpoint ({', '.join(broken)})"))
    return SafetyResult(q, Verdict.CLAMPED if reasons else Verdict.PASS, tuple(reasons))


def safe_hold(
    current_m: np.ndarray, *, actor_ground_m: np.ndarray | None, params: SafetyParams, actor_velocity_mps: np.ndarray | None = None
) -> np.ndarray | None:
    """Where a hold may put the drone: where it is, or when that is inside the actor's keep-out
    (``ActorKeepOut``) the move out of it (within the step); None when neither is inside the limits."""
    current = np.asarray(current_m, dtype=float)
    limits = params.vehicle_limits()
    if not limits.contains(current):
        return None
    actor = None if actor_ground_m is None else np.asarray(actor_ground_m, dtype=float)
    velocity = None if actor_velocity_mps is None or not np.all(np.isfinite(actor_velocity_mps)) else actor_velocity_mps
    if actor is None or not np.all(np.isfinite(actor)):
        return current.copy()
    keep_out = ActorKeepOut.of(actor, velocity_mps=velocity, params=params)
    if keep_out.distance_m(current) >= keep_out.radius_m:
        return current.copy()
    out = _out_of_radius(current, keep_out, params.max_step_m)
    return out if limits.contains(out) else None


def _out_of_radius(current: np.ndarray, keep_out: ActorKeepOut, reach: float) -> np.ndarray:
    """A horizontal move of at most ``reach`` straight away from the keep-out's nearest path point."""
    e = current - keep_out.nearest_m(current)
    horizontal = np.array([e[0], e[1], 0.0])
    direction = horizontal / np.linalg.norm(horizontal) if np.linalg.norm(horizontal) > 1e-9 else np.array([1.0, 0.0, 0.0])
    return current + direction * min(reach, keep_out.radius_m)


class Action(str, Enum):
    FLY = "fly"
    """Send the checked setpoint."""
    HOLD = "hold"
    """Command a hold at the current position."""
    SILENT = "silent"
    """Send nothing: the link is down (the autopilot's own failsafe is in charge)."""


def failsafe(
    now_ns: int, *, track_status: TrackStatus | None, last_frame_ns: int | None, drone_fault: str, params: SafetyParams
) -> tuple[Action, str]:
    """What the loop may do now, and why: the vehicle first (its link, its reported position), then the camera, then the track."""
    if drone_fault:
        return Action.SILENT, f"{drone_fault}: not commanding"
    if last_frame_ns is None or now_ns - last_frame_ns > params.frame_timeout_s * 1e9:
        return Action.HOLD, "no camera frame"
    if track_status is None or track_status is TrackStatus.LOST:
        return Action.HOLD, "no actor track" if track_status is None else "track lost"
    return Action.FLY, ""
