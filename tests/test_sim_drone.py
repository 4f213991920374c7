"""The kinematic drone: limits, convergence, yaw rate, gimbal aim, reported-pose noise."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ppacap.backends.drone import DroneBackend, Setpoint, drone_from_camera
from ppacap.geometry.transforms import transform_from_pose
from ppacap.sim.drone import DroneLimits, SimDrone


def fly(drone: SimDrone, setpoint: Setpoint, seconds: float, dt: float = 1 / 15):
    drone.send_setpoint(setpoint)
    speeds, positions = [], [drone.position_m.copy()]
    for _ in range(int(seconds / dt)):
        drone.advance(dt)
        speeds.append(np.linalg.norm(drone.velocity_mps))
        positions.append(drone.position_m.copy())
    return np.array(speeds), np.array(positions)


def test_respects_speed_and_acceleration_limits_and_arrives():
    limits = DroneLimits(max_speed_mps=2.0, max_accel_mps2=1.5)
    drone = SimDrone(position_m=[0.0, 0.0, 2.0], limits=limits)
    target = np.array([20.0, 5.0, 3.0])
    speeds, positions = fly(drone, Setpoint(target, target + [5.0, 0.0, -2.0]), 25.0)
    assert speeds.max() <= 2.0 + 1e-9
    assert np.abs(np.diff(speeds)).max() <= 1.5 / 15 + 1e-9
    assert np.linalg.norm(positions[-1] - target) < 0.05


def test_the_drone_stays_inside_its_position_limits():
    limits = DroneLimits(min_position_m=(-5.0, -5.0, 1.0), max_position_m=(5.0, 5.0, 4.0))
    drone = SimDrone(position_m=[0.0, 0.0, 2.0], limits=limits)
    _, positions = fly(drone, Setpoint(np.array([30.0, -30.0, -3.0]), np.zeros(3)), 20.0)
    assert np.all(positions >= np.array([-5.0, -5.0, 1.0]) - 1e-9) and np.all(positions <= np.array([5.0, 5.0, 4.0]) + 1e-9)
    assert positions[-1] == pytest.approx([5.0, -5.0, 1.0], abs=0.05)


def test_yaw_rate_is_limited_and_the_gimbal_aims_at_the_target():
    drone = SimDrone(position_m=[0.0, 0.0, 3.0], limits=DroneLimits(max_yaw_rate_radps=math.radians(45)))
    look_at = np.array([-6.0, 0.01, 1.0])  # behind the drone: a half turn
    drone.send_setpoint(Setpoint(np.array([0.0, 0.0, 3.0]), look_at))
    drone.advance(1.0)
    assert abs(drone.yaw_rad) == pytest.approx(math.radians(45), abs=1e-9)
    for _ in range(60):
        drone.advance(1 / 15)
    world_from_camera = drone.world_from_camera()
    axis = world_from_camera[:3, 2]
    to_target = look_at - world_from_camera[:3, 3]
    assert np.degrees(np.arccos(np.clip(axis @ to_target / np.linalg.norm(to_target), -1, 1))) < 0.5
    assert world_from_camera[2, 0] == pytest.approx(0.0, abs=1e-12), "image x stays level"


def test_camera_mount_at_zero_pitch_looks_along_the_body_x_axis():
    optical = drone_from_camera(0.0)
    assert optical[:3, 2] == pytest.approx([1.0, 0.0, 0.0])
    assert optical[:3, 1] == pytest.approx([0.0, 0.0, -1.0]), "image down is body down"
    assert drone_from_camera(math.pi / 2)[:3, 2] == pytest.approx([0.0, 0.0, -1.0], abs=1e-12)


def test_reported_pose_noise_is_seeded_and_the_truth_is_not_affected():
    a = SimDrone(position_m=[1.0, 2.0, 3.0], localization_sigma_m=0.2, seed=9)
    b = SimDrone(position_m=[1.0, 2.0, 3.0], localization_sigma_m=0.2, seed=9)
    reported = [transform_from_pose(a.state(i).pose)[:3, 3] for i in range(200)]
    assert np.array_equal(reported[0], transform_from_pose(b.state(0).pose)[:3, 3])
    errors = np.array(reported) - [1.0, 2.0, 3.0]
    assert errors.std() == pytest.approx(0.2, rel=0.15)
    assert np.array_equal(a.world_from_drone()[:3, 3], [1.0, 2.0, 3.0])


def test_the_simulator_implements_the_drone_interface():
    drone = SimDrone(position_m=[0.0, 0.0, 2.0])
    assert isinstance(drone, DroneBackend)
    state = drone.state(42)
    assert (state.stamp_ns, state.source.name, state.pose.position.z) == (42, "SIM", 2.0)
