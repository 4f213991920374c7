"""The safety module: no setpoint it passes breaks a limit; failsafes in the documented order."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ppacap.live.safety import Action, ActorKeepOut, SafetyParams, Verdict, check_setpoint, failsafe, safe_hold
from ppacap.messages.ppacap import TrackStatus

PARAMS = SafetyParams(
    geofence_m=8.0,
    min_altitude_m=1.0,
    max_altitude_m=6.0,
    safe_radius_m=3.0,
    max_speed_mps=2.0,
    max_step_m=1.0,
)
coordinate = st.floats(-15, 15)
point = st.tuples(coordinate, coordinate, st.floats(-2, 9)).map(np.array)


velocity = st.tuples(st.floats(-2, 2), st.floats(-2, 2)).map(lambda v: np.array([v[0], v[1], 0.0]))


@settings(max_examples=300, deadline=None)
@given(
    current=point, target=point, previous=point, actor=st.tuples(st.floats(-9, 9), st.floats(-7, 7)), dt=st.floats(0.0, 1.0),
    actor_velocity=velocity | st.none(),
)  # fmt: skip
def test_a_passed_setpoint_keeps_every_limit(current, target, previous, actor, dt, actor_velocity):
    actor_m = np.array([actor[0], actor[1], 0.0])
    result = check_setpoint(
        target, current_m=current, previous_m=previous, actor_ground_m=actor_m, dt_s=dt, params=PARAMS, actor_velocity_mps=actor_velocity
    )
    q = result.setpoint_m
    assert np.all(np.isfinite(q))
    if result.verdict is Verdict.HOLD:
        assert np.array_equal(q, current) and result.reasons
        return
    assert np.linalg.norm(q - current) <= PARAMS.max_step_m + 1e-9
    assert np.linalg.norm(q - previous) <= PARAMS.max_speed_mps * dt + 1e-9
    assert -8 - 1e-9 <= q[0] <= 8 + 1e-9 and -8 - 1e-9 <= q[1] <= 8 + 1e-9 and 1 - 1e-9 <= q[2] <= 6 + 1e-9
    keep_out = ActorKeepOut.of(actor_m, velocity_mps=actor_velocity, params=PARAMS)
    start, end = keep_out.distance_m(current), keep_out.distance_m(q)
    assert end >= min(PARAMS.safe_radius_m, start) - 1e-9, "never into the actor's keep-out, never deeper"
    walked = [actor_m + t * (keep_out.end_m - actor_m) for t in np.linspace(0.0, 1.0, 11)]
    assert min(np.linalg.norm(q - a) for a in walked) >= min(PARAMS.safe_radius_m, start) - 1e-9, "clear of the walk ahead too"
    assert (result.verdict is Verdict.PASS) == (not result.reasons)


def test_the_drone_gives_way_before_a_walking_actor_reaches_it():
    """A hovering camera 1 m outside the radius of an actor walking at it at 1.5 m/s is sent away
    now (the walk over the 1 s lookahead comes within 3 m), not once the actor is inside."""
    actor, hover = np.zeros(3), np.array([4.0, 0.0, 0.0]) + np.array([0.0, 0.0, 1.0])
    towards = np.array([1.5, 0.0, 0.0])
    standing = check_setpoint(hover, current_m=hover, actor_ground_m=actor, dt_s=0.1, params=PARAMS)
    assert standing.verdict is Verdict.PASS
    walking = check_setpoint(hover, current_m=hover, actor_ground_m=actor, dt_s=0.1, params=PARAMS, actor_velocity_mps=towards)
    assert walking.verdict is not Verdict.HOLD and walking.setpoint_m[0] > hover[0], walking.reasons
    away = check_setpoint(hover, current_m=hover, actor_ground_m=actor, dt_s=0.1, params=PARAMS, actor_velocity_mps=-towards)
    assert away.verdict is Verdict.PASS, "an actor walking away leaves the camera where it is"
    assert safe_hold(hover, actor_ground_m=actor, params=PARAMS)[0] == pytest.approx(hover[0])
    assert safe_hold(hover, actor_ground_m=actor, params=PARAMS, actor_velocity_mps=towards)[0] > hover[0]


def test_safe_setpoints_pass_and_unsafe_ones_are_clamped_with_reasons():
    actor = np.array([0.0, 0.0, 0.0])
    ok = check_setpoint(np.array([5.0, 0.5, 2.0]), current_m=np.array([5.0, 0.0, 2.0]), actor_ground_m=actor, dt_s=0.5, params=PARAMS)
    assert ok.verdict is Verdict.PASS and np.allclose(ok.setpoint_m, [5.0, 0.5, 2.0])
    far = check_setpoint(np.array([9.0, 0.0, 2.0]), current_m=np.array([5.0, 0.0, 2.0]), actor_ground_m=actor, dt_s=0.2, params=PARAMS)
    assert far.verdict is Verdict.CLAMPED and far.setpoint_m[0] == pytest.approx(6.0) and "step limit" in far.reasons
    jump = check_setpoint(
        np.array([6.0, 0.0, 2.0]),
        current_m=np.array([5.0, 0.0, 2.0]),
        previous_m=np.array([5.0, 0.0, 2.0]),
        actor_ground_m=actor,
        dt_s=0.2,
        params=PARAMS,
    )
    assert jump.setpoint_m[0] == pytest.approx(5.4) and "speed limit" in jump.reasons
    close = check_setpoint(np.array([3.5, 0.0, 0.5]), current_m=np.array([4.0, 0.0, 1.5]), actor_ground_m=actor, dt_s=1.0, params=PARAMS)
    assert close.verdict is Verdict.CLAMPED and close.setpoint_m[2] == pytest.approx(1.0)
    inside = check_setpoint(np.array([0.0, 0.0, 2.0]), current_m=np.array([2.0, 0.0, 2.0]), actor_ground_m=actor, dt_s=1.0, params=PARAMS)
    assert inside.setpoint_m[0] == pytest.approx(3.0) and "inside the safety radius: moving out" in inside.reasons
    broken = check_setpoint(
        np.array([math.nan, 0.0, 2.0]), current_m=np.array([5.0, 0.0, 2.0]), actor_ground_m=actor, dt_s=0.1, params=PARAMS
    )
    assert broken.verdict is Verdict.HOLD and "non-finite" in broken.reasons[0]


def test_failsafes_in_order_link_camera_track():
    now = 10_000_000_000
    assert failsafe(now, track_status=TrackStatus.TRACKING, last_frame_ns=now, drone_fault="link lost", params=PARAMS) == (
        Action.SILENT,
        "link lost: not commanding",
    )
    assert failsafe(now, track_status=TrackStatus.TRACKING, last_frame_ns=now - 600_000_000, drone_fault="", params=PARAMS) == (
        Action.HOLD,
        "no camera frame",
    )
    assert failsafe(now, track_status=TrackStatus.LOST, last_frame_ns=now, drone_fault="", params=PARAMS) == (Action.HOLD, "track lost")
    assert failsafe(now, track_status=TrackStatus.COASTING, last_frame_ns=now, drone_fault="", params=PARAMS) == (Action.FLY, "")


def test_limits_must_be_ordered_and_positive():
    with pytest.raises(ValueError):
        SafetyParams(min_altitude_m=5.0, max_altitude_m=2.0)
    with pytest.raises(ValueError):
        SafetyParams(geofence_m=-3.0)
