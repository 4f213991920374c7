"""Seeded property tests of every transform helper (round trips, frames, conventions)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from ppacap.geometry.transforms import (
    Transform,
    invert_transform,
    look_at_rotation,
    make_transform,
    matrix_from_quat,
    ns_from_seconds,
    pose_from_transform,
    quat_from_matrix,
    quat_from_yaw,
    quat_multiply,
    seconds_from_ns,
    transform_from_pose,
    transform_points,
    wrap_angle,
    yaw_from_matrix,
)

finite = st.floats(-10, 10, allow_nan=False, allow_infinity=False)
quats = arrays(np.float64, 4, elements=st.floats(-1, 1, allow_nan=False)).filter(lambda q: np.linalg.norm(q) > 0.1)
vectors = arrays(np.float64, 3, elements=finite)
points = arrays(np.float64, (5, 3), elements=finite)


def rotation(q) -> np.ndarray:
    return matrix_from_quat(q)


@given(quats)
def test_matrix_from_quat_is_a_rotation(q):
    r = rotation(q)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(r) == pytest.approx(1.0)


@given(quats)
def test_quat_matrix_round_trip_up_to_sign(q):
    unit = q / np.linalg.norm(q)
    back = quat_from_matrix(rotation(q))
    assert back[3] >= 0
    assert np.allclose(back, unit, atol=1e-9) or np.allclose(back, -unit, atol=1e-9)


def test_quat_from_matrix_is_vectorized():
    rng = np.random.default_rng(3)
    q = rng.normal(size=(7, 4))
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q *= np.sign(q[:, 3:4])
    np.testing.assert_allclose(quat_from_matrix(matrix_from_quat(q)), q, atol=1e-12)


@given(quats, quats)
def test_quat_multiply_matches_matrix_product(a, b):
    np.testing.assert_allclose(rotation(quat_multiply(a, b)), rotation(a) @ rotation(b), atol=1e-9)


@given(quats, vectors, points)
def test_invert_transform_undoes_it(q, t, p):
    dst_from_src = make_transform(rotation(q), t)
    src_from_dst = invert_transform(dst_from_src)
    np.testing.assert_allclose(transform_points(src_from_dst, transform_points(dst_from_src, p)), p, atol=1e-9)
    np.testing.assert_allclose(src_from_dst @ dst_from_src, np.eye(4), atol=1e-12)


@given(quats, vectors, quats, vectors, points)
def test_composition_applies_right_to_left(qa, ta, qb, tb, p):
    world_from_drone = Transform(make_transform(rotation(qa), ta), dst="world", src="drone")
    drone_from_camera = Transform(make_transform(rotation(qb), tb), dst="drone", src="camera")
    world_from_camera = world_from_drone @ drone_from_camera
    assert (world_from_camera.dst, world_from_camera.src) == ("world", "camera")
    np.testing.assert_allclose(world_from_camera.apply(p), world_from_drone.apply(drone_from_camera.apply(p)), atol=1e-9)


def test_composition_refuses_mismatched_frames():
    world_from_drone = Transform(np.eye(4), dst="world", src="drone")
    camera_from_drone = Transform(np.eye(4), dst="camera", src="drone")
    with pytest.raises(ValueError, match="frame 'drone' != 'camera'"):
        world_from_drone @ camera_from_drone
    assert (world_from_drone @ camera_from_drone.inverse()).src == "camera"


@given(quats, vectors)
def test_pose_and_frame_transform_messages_round_trip(q, t):
    parent_from_child = make_transform(rotation(q), t)
    np.testing.assert_allclose(transform_from_pose(pose_from_transform(parent_from_child)), parent_from_child, atol=1e-9)
    transform = Transform(parent_from_child, dst="world", src="camera")
    message = transform.to_message(123)
    assert (message.parent_frame_id, message.child_frame_id, message.timestamp.to_ns()) == ("world", "camera", 123)
    np.testing.assert_allclose(Transform.from_message(message).matrix, parent_from_child, atol=1e-9)


@given(st.floats(-3.1, 3.1))
def test_yaw_round_trip(yaw):
    assert yaw_from_matrix(rotation(quat_from_yaw(yaw))) == pytest.approx(yaw, abs=1e-9)


def test_yaw_is_counter_clockwise_from_x():
    np.testing.assert_allclose(rotation(quat_from_yaw(np.pi / 2)) @ [1, 0, 0], [0, 1, 0], atol=1e-12)


@given(st.floats(-100, 100))
def test_wrap_angle_range_and_equivalence(angle):
    wrapped = wrap_angle(angle)
    assert -np.pi <= wrapped < np.pi
    assert np.cos(wrapped) == pytest.approx(np.cos(angle), abs=1e-9)
    assert np.sin(wrapped) == pytest.approx(np.sin(angle), abs=1e-9)


@given(vectors, vectors)
def test_look_at_points_optical_axis_at_target_with_level_x(eye, target):
    direction = target - eye
    if np.linalg.norm(direction) < 1e-3 or np.linalg.norm(direction[:2]) < 1e-3 * np.linalg.norm(direction):
        return
    world_from_camera = look_at_rotation(eye, target)
    forward, right, down = world_from_camera[:, 2], world_from_camera[:, 0], world_from_camera[:, 1]
    np.testing.assert_allclose(forward, direction / np.linalg.norm(direction), atol=1e-9)
    assert abs(right[2]) < 1e-9, "camera x axis stays level"
    assert down[2] <= 1e-12, "image y points down in the world"
    assert np.linalg.det(world_from_camera) == pytest.approx(1.0)


def test_look_at_refuses_vertical_view():
    with pytest.raises(ValueError, match="parallel"):
        look_at_rotation([0, 0, 5], [0, 0, 0])


@given(st.integers(0, 10**18))
def test_ns_seconds_round_trip(stamp_ns):
    assert abs(ns_from_seconds(seconds_from_ns(stamp_ns)) - stamp_ns) <= max(1, stamp_ns * 1e-15)


@given(vectors)
def test_rotation_from_rotvec_is_a_rotation_about_its_axis(rotvec):
    from ppacap.geometry.transforms import rotation_from_rotvec

    rotation = rotation_from_rotvec(np.asarray(rotvec))
    np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(rotation) == pytest.approx(1.0)
    np.testing.assert_allclose(rotation @ np.asarray(rotvec), rotvec, atol=1e-9)
