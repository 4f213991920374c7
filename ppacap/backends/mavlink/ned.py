"""MAVLink's local NED frame and FRD body axes, converted to ppacap's frames: the one place.

The vehicle's local origin (its EKF origin) becomes the world origin, and world is ENU:
x east, y north, z up (docs/conventions.md asks only for z up). So a NED position (n, e, d)
is world (e, n, -d), a NED heading psi (clockwise from north) is world yaw pi/2 - psi, and
the body frame FRD (x forward, y right, z down) is ppacap's FLU with y and z negated.
"""

from __future__ import annotations

import numpy as np

from ppacap.geometry.transforms import make_transform, wrap_angle

WORLD_FROM_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
"""Rotation taking NED coordinates to world (ENU); it is its own inverse."""
FRD_FROM_FLU = np.diag([1.0, -1.0, -1.0])


def world_from_ned_point(ned_m: np.ndarray) -> np.ndarray:
    """World coordinates (..., 3) of NED points (..., 3), metres."""
    return np.asarray(ned_m, dtype=float) @ WORLD_FROM_NED.T


def ned_from_world_point(world_m: np.ndarray) -> np.ndarray:
    """NED coordinates (..., 3) of world points (..., 3), metres."""
    return np.asarray(world_m, dtype=float) @ WORLD_FROM_NED  # the rotation is symmetric and orthogonal


def world_yaw_from_ned(yaw_ned_rad: float) -> float:
    """World yaw (counter-clockwise from +x = east) of a NED heading (clockwise from north)."""
    return wrap_angle(np.pi / 2 - yaw_ned_rad)


def ned_yaw_from_world(yaw_rad: float) -> float:
    """NED heading of a world yaw; the inverse of ``world_yaw_from_ned``."""
    return wrap_angle(np.pi / 2 - yaw_rad)


def ned_from_frd(roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """3x3 rotation of the FRD body in NED from MAVLink ATTITUDE's Euler angles (Z-Y-X order)."""
    cr, sr, cp, sp, cy, sy = np.cos(roll_rad), np.sin(roll_rad), np.cos(pitch_rad), np.sin(pitch_rad), np.cos(yaw_rad), np.sin(yaw_rad)
    rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return rz @ ry @ rx


def world_from_drone(position_ned_m: np.ndarray, roll_rad: float, pitch_rad: float, yaw_rad: float) -> np.ndarray:
    """4x4 world_from_drone (FLU body) from LOCAL_POSITION_NED's position and ATTITUDE's angles."""
    rotation = WORLD_FROM_NED @ ned_from_frd(roll_rad, pitch_rad, yaw_rad) @ FRD_FROM_FLU
    return make_transform(rotation, world_from_ned_point(position_ned_m))
