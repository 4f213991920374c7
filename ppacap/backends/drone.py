"""The drone interface every backend implements (the simulator, MAVLink), its setpoint, and the
camera mount: where the gimbal holds the optical frame in the drone's body frame (FLU)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from ppacap.geometry.transforms import make_transform
from ppacap.messages.ppacap import DroneState

CAMERA_OFFSET_M = np.array([0.10, 0.0, -0.05])
"""Gimbal position in the drone body frame (FLU)."""
GIMBAL_PITCH_LIMITS_RAD = (math.radians(-30.0), math.radians(90.0))
"""Camera pitch below the horizon: from 30 degrees up to straight down."""

# Optical frame (x right, y down, z forward) of a level camera looking along body +x.
_BODY_FROM_LEVEL_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class Setpoint:
    """Where the drone should be and what its camera should look at, world frame."""

    position_m: np.ndarray
    look_at_m: np.ndarray


@runtime_checkable
class DroneBackend(Protocol):
    """What the flight loop needs from any drone: the simulator here, MAVLink for real vehicles."""

    gimbal_pitch_rad: float

    @property
    def position_m(self) -> np.ndarray: ...

    @property
    def fault(self) -> str:
        """Why the vehicle may not be commanded now (the link is down, its reported position is
        implausible); empty when it may. While there is one, the backend sends nothing."""
        ...

    def send_setpoint(self, setpoint: Setpoint) -> None: ...

    def hold(self, position_m: np.ndarray | None = None) -> None:
        """Stay at ``position_m`` (world frame; default: where the vehicle is), keeping the heading."""
        ...

    def advance(self, dt_s: float) -> None:
        """Let ``dt_s`` of flight pass (the simulator integrates; a real vehicle needs nothing)."""
        ...

    def world_from_drone(self) -> np.ndarray: ...

    def world_from_camera(self) -> np.ndarray: ...

    def state(self, stamp_ns: int) -> DroneState: ...

    def events(self) -> list[str]:
        """What happened on the link since the last call, for the recording."""
        ...

    def close(self) -> None: ...


def drone_from_camera(gimbal_pitch_rad: float) -> np.ndarray:
    """4x4 transform of the optical camera frame in the body frame for a gimbal pitch (down > 0)."""
    c, s = math.cos(gimbal_pitch_rad), math.sin(gimbal_pitch_rad)
    pitch_down = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])  # about body +y
    return make_transform(pitch_down @ _BODY_FROM_LEVEL_OPTICAL, CAMERA_OFFSET_M)
