"""The actor's root trajectory: a timeline of unicycle segments (constant speed and yaw rate).

Walking heading always equals the walking direction, as the paper's heading estimator assumes.
Each segment also fixes the gait cadence, so the gait phase is an exact function of time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

import numpy as np

from ppacap.geometry.transforms import wrap_angle

MAX_SPEED_MPS = 1.5
TURN_RATE_RADPS = 1.2
STEPPING_CADENCE_HZ = 0.8
"""Strides per second while turning in place."""


def stride_length_m(speed_mps: float, leg_length_m: float = 0.9) -> float:
    """Stride (two steps) length of a walk at a given speed, scaled by leg length.

    About 1.4 m at 1.4 m/s and 0.8 m at 0.5 m/s for a 0.9 m leg, as in human gait data.
    """
    return 1.4 * (leg_length_m / 0.9) * (max(speed_mps, 1e-3) / 1.4) ** 0.55


class SegmentKind(str, Enum):
    WALK = "walk"
    TURN = "turn"
    STAND = "stand"


@dataclass(frozen=True)
class Segment:
    kind: SegmentKind
    start_s: float
    duration_s: float
    start_xy_m: tuple[float, float]
    start_yaw_rad: float
    speed_mps: float
    yaw_rate_radps: float
    cadence_hz: float
    start_phase: float

    def at(self, time_s: float) -> tuple[np.ndarray, float]:
        """Position (2,) and yaw at a time inside the segment (unicycle closed form)."""
        tau = min(max(time_s - self.start_s, 0.0), self.duration_s)
        yaw = self.start_yaw_rad + self.yaw_rate_radps * tau
        x0, y0 = self.start_xy_m
        if abs(self.yaw_rate_radps) < 1e-9:
            return np.array([x0 + self.speed_mps * tau * math.cos(yaw), y0 + self.speed_mps * tau * math.sin(yaw)]), yaw
        radius = self.speed_mps / self.yaw_rate_radps
        return (
            np.array(
                [
                    x0 + radius * (math.sin(yaw) - math.sin(self.start_yaw_rad)),
                    y0 - radius * (math.cos(yaw) - math.cos(self.start_yaw_rad)),
                ]
            ),
            yaw,
        )


@dataclass(frozen=True)
class ActorState:
    """The actor's root and gait at one instant."""

    xy_m: np.ndarray
    yaw_rad: float
    speed_mps: float
    yaw_rate_radps: float
    gait_phase: float
    kind: SegmentKind
    stride_m: float = 0.0
    """Stride length of the walk (speed / cadence); 0 unless walking."""


class Scenario(str, Enum):
    LINE = "line"
    CIRCLE = "circle"
    WAYPOINTS = "waypoints"
    STOP_AND_TURN = "stop-and-turn"


class ActorPath:
    """A timeline of segments built from a scenario; ``state(t)`` is exact and stateless."""

    def __init__(self, segments: list[Segment]) -> None:
        if not segments:
            raise ValueError("an actor path needs at least one segment")
        self.segments = segments
        self._starts = np.array([s.start_s for s in segments])

    @property
    def duration_s(self) -> float:
        last = self.segments[-1]
        return last.start_s + last.duration_s

    def state(self, time_s: float) -> ActorState:
        index = max(int(np.searchsorted(self._starts, time_s, side="right")) - 1, 0)
        segment = self.segments[index]
        if time_s > segment.start_s + segment.duration_s:  # past the end: stand where it stopped
            xy, yaw = segment.at(time_s)
            phase = (segment.start_phase + segment.cadence_hz * segment.duration_s) % 1.0
            return ActorState(xy, yaw, 0.0, 0.0, phase, SegmentKind.STAND)
        xy, yaw = segment.at(time_s)
        phase = (segment.start_phase + segment.cadence_hz * (time_s - segment.start_s)) % 1.0
        walking = segment.kind is SegmentKind.WALK
        stride = segment.speed_mps / segment.cadence_hz if walking else 0.0
        return ActorState(xy, yaw, segment.speed_mps, segment.yaw_rate_radps, phase, segment.kind, stride)

    @classmethod
    def build(
        cls,
        scenario: Scenario,
        *,
        duration_s: float,
        speed_mps: float = 1.0,
        seed: int = 0,
        leg_length_m: float = 0.9,
        radius_m: float = 4.0,
    ) -> ActorPath:
        """The timeline of a scenario, covering at least ``duration_s``."""
        if not 0.0 <= speed_mps <= MAX_SPEED_MPS:
            raise ValueError(f"speed {speed_mps} m/s is outside [0, {MAX_SPEED_MPS}]")
        builder = _Builder(leg_length_m)
        rng = np.random.default_rng(seed)
        if scenario is Scenario.LINE:
            builder.walk(speed_mps, duration_s)
        elif scenario is Scenario.CIRCLE:
            builder.walk(speed_mps, duration_s, yaw_rate_radps=speed_mps / radius_m)
        elif scenario is Scenario.WAYPOINTS:
            while builder.time_s < duration_s:
                target = rng.uniform(-6.0, 6.0, size=2)
                offset = target - builder.xy
                builder.turn_to(math.atan2(offset[1], offset[0]))
                speed = float(rng.uniform(0.5, 1.0)) * max(speed_mps, 0.1) if speed_mps > 0 else 0.0
                distance = float(np.linalg.norm(offset))
                builder.walk(speed, distance / speed if speed > 0 else duration_s)
        else:
            while builder.time_s < duration_s:
                builder.walk(speed_mps, 3.0)
                builder.stand(1.0)
                builder.turn_to(builder.yaw + float(rng.choice([-1.0, 1.0])) * math.pi / 2)
                builder.stand(0.5)
        return cls(builder.segments)


class _Builder:
    def __init__(self, leg_length_m: float) -> None:
        self.leg_length_m = leg_length_m
        self.segments: list[Segment] = []
        self.time_s = 0.0
        self.xy = np.zeros(2)
        self.yaw = 0.0
        self.phase = 0.0

    def _add(self, kind: SegmentKind, duration_s: float, speed: float, yaw_rate: float, cadence: float) -> None:
        if duration_s <= 0:
            return
        segment = Segment(
            kind, self.time_s, duration_s, (float(self.xy[0]), float(self.xy[1])), self.yaw, speed, yaw_rate, cadence, self.phase
        )
        self.segments.append(segment)
        self.xy, self.yaw = segment.at(self.time_s + duration_s)
        self.time_s += duration_s
        self.phase = (self.phase + cadence * duration_s) % 1.0

    def walk(self, speed: float, duration_s: float, yaw_rate_radps: float = 0.0) -> None:
        if speed <= 0:
            self.stand(duration_s)
            return
        self._add(SegmentKind.WALK, duration_s, speed, yaw_rate_radps, speed / stride_length_m(speed, self.leg_length_m))

    def stand(self, duration_s: float) -> None:
        self._add(SegmentKind.STAND, duration_s, 0.0, 0.0, 0.0)

    def turn_to(self, yaw_rad: float) -> None:
        delta = wrap_angle(yaw_rad - self.yaw)
        self._add(SegmentKind.TURN, abs(delta) / TURN_RATE_RADPS, 0.0, math.copysign(TURN_RATE_RADPS, delta), STEPPING_CADENCE_HZ)
