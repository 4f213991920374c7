"""A kinematic multirotor with a pitch gimbal, behind the drone interface (ppacap.backends.drone).

Setpoints in (a position and a point for the camera to look at), state out. The simulated drone
tracks the position with velocity and acceleration limits, yaws towards the look-at point at a
limited rate, and points its gimbal at it; the reported pose can carry localization noise.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ppacap.backends.drone import CAMERA_OFFSET_M, GIMBAL_PITCH_LIMITS_RAD, Setpoint, drone_from_camera
from ppacap.geometry.transforms import make_transform, matrix_from_quat, pose_from_transform, quat_from_yaw, wrap_angle
from ppacap.messages.foxglove import Vector3
from ppacap.messages.ppacap import DroneSource, DroneState


@dataclass(frozen=True)
class DroneLimits:
    """Flight envelope of the simulated drone; positions are world-frame, metres."""

    max_speed_mps: float = 3.0
    max_accel_mps2: float = 2.5
    max_yaw_rate_radps: float = math.radians(90.0)
    position_gain_per_s: float = 1.2
    min_position_m: tuple[float, float, float] = (-500.0, -500.0, 0.3)
    """Lower corner of the box the drone stays in (z: the minimum altitude)."""
    max_position_m: tuple[float, float, float] = (500.0, 500.0, 60.0)
    """Upper corner of that box (z: the maximum altitude)."""


@dataclass
class SimDrone:
    """The built-in kinematic drone. ``advance(dt)`` integrates it towards the last setpoint."""

    position_m: np.ndarray
    yaw_rad: float = 0.0
    limits: DroneLimits = field(default_factory=DroneLimits)
    localization_sigma_m: float = 0.0
    seed: int = 0
    velocity_mps: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gimbal_pitch_rad: float = 0.0
    _setpoint: Setpoint | None = field(default=None, init=False, repr=False)

    def __post_init__(self) -> None:
        self.position_m = np.asarray(self.position_m, dtype=float)
        self._rng = np.random.default_rng(self.seed)

    fault = ""
    """The simulator's link never drops and its reports are the simulation's."""

    def send_setpoint(self, setpoint: Setpoint) -> None:
        self._setpoint = setpoint

    def hold(self, position_m: np.ndarray | None = None) -> None:
        if self._setpoint is not None:
            look_at = self._setpoint.look_at_m
        else:  # a point straight ahead of the camera
            world_from_camera = self.world_from_camera()
            look_at = world_from_camera[:3, 3] + world_from_camera[:3, 2]
        target = self.position_m.copy() if position_m is None else np.asarray(position_m, dtype=float)
        self._setpoint = Setpoint(position_m=target, look_at_m=look_at)

    def events(self) -> list[str]:
        return []

    def close(self) -> None:
        """Nothing to release."""

    def advance(self, dt_s: float) -> None:
        if self._setpoint is None or dt_s <= 0:
            return
        limits = self.limits
        target = np.clip(self._setpoint.position_m, limits.min_position_m, limits.max_position_m)
        desired = limits.position_gain_per_s * (target - self.position_m)
        speed = np.linalg.norm(desired)
        if speed > limits.max_speed_mps:
            desired *= limits.max_speed_mps / speed
        change = desired - self.velocity_mps
        max_change = limits.max_accel_mps2 * dt_s
        if np.linalg.norm(change) > max_change:
            change *= max_change / np.linalg.norm(change)
        previous = self.velocity_mps
        self.velocity_mps = previous + change
        moved = self.position_m + 0.5 * (previous + self.velocity_mps) * dt_s
        self.position_m = np.clip(moved, limits.min_position_m, limits.max_position_m)
        view = self._setpoint.look_at_m - self.position_m
        if np.hypot(view[0], view[1]) > 1e-6:
            yaw_error = wrap_angle(math.atan2(view[1], view[0]) - self.yaw_rad)
            max_turn = limits.max_yaw_rate_radps * dt_s
            self.yaw_rad = wrap_angle(self.yaw_rad + max(-max_turn, min(max_turn, yaw_error)))
        self.gimbal_pitch_rad = self.pitch_towards(self._setpoint.look_at_m)

    def pitch_towards(self, target_m: np.ndarray) -> float:
        """The gimbal pitch that aims the camera's optical axis at a target (limits applied)."""
        camera_m = self.world_from_drone()[:3, :3] @ CAMERA_OFFSET_M + self.position_m
        view = np.asarray(target_m) - camera_m
        pitch = math.atan2(-view[2], math.hypot(view[0], view[1]))
        return min(max(pitch, GIMBAL_PITCH_LIMITS_RAD[0]), GIMBAL_PITCH_LIMITS_RAD[1])

    def world_from_drone(self) -> np.ndarray:
        """The true pose (4x4); the simulator renders from it."""
        return make_transform(matrix_from_quat(quat_from_yaw(self.yaw_rad)), self.position_m)

    def world_from_camera(self) -> np.ndarray:
        return self.world_from_drone() @ drone_from_camera(self.gimbal_pitch_rad)

    def state(self, stamp_ns: int) -> DroneState:
        """The reported state: the true pose plus localization noise, if configured."""
        reported = self.world_from_drone()
        if self.localization_sigma_m > 0:
            reported[:3, 3] += self._rng.normal(0.0, self.localization_sigma_m, 3)
        vx, vy, vz = (float(v) for v in self.velocity_mps)
        return DroneState(
            stamp_ns=stamp_ns,
            pose=pose_from_transform(reported),
            velocity_mps=Vector3(x=vx, y=vy, z=vz),
            gimbal_pitch_rad=self.gimbal_pitch_rad,
            source=DroneSource.SIM,
            mode="sim",
        )
