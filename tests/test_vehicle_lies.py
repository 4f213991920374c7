"""Safe when the vehicle lies: every setpoint inside the limits, holds included, whatever position is reported.

The pure safety path is driven by hypothesis with hostile reported positions and plans; the
MAVLink backend against the emulator reporting impossible positions (a climb to 60 m, a jump to
(500, 500), NaN), a second vehicle on the link and a sender that is not the vehicle.
"""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_mavlink import behind_the_actor, free_port, wait_until

from ppacap.backends.drone import Setpoint
from ppacap.backends.limits import VehicleLimits
from ppacap.backends.mavlink import ned
from ppacap.backends.mavlink.emulator import Autopilot, VehicleEmulator
from ppacap.backends.mavlink.link import LinkState, MavlinkDrone, mavutil_module
from ppacap.errors import PpacapError
from ppacap.live.safety import SafetyParams, Verdict, check_setpoint, safe_hold

PARAMS = SafetyParams(geofence_m=20.0, min_altitude_m=1.0, max_altitude_m=8.0, safe_radius_m=3.0, max_step_m=1.0, max_speed_mps=3.0)
LIMITS = PARAMS.vehicle_limits()

hostile = st.one_of(
    st.floats(-1e6, 1e6),
    st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -60.0, 500.0, 1e300]),
)
point = st.tuples(hostile, hostile, hostile).map(lambda p: np.array(p, dtype=float))
actor = st.one_of(st.none(), st.tuples(st.floats(-25, 25), st.floats(-25, 25)).map(lambda p: np.array([p[0], p[1], 0.0])))


def outside_radius_or_moving_out(q: np.ndarray, current: np.ndarray, actor_m: np.ndarray | None) -> bool:
    if actor_m is None:
        return True
    return np.linalg.norm(q - actor_m) >= min(PARAMS.safe_radius_m, np.linalg.norm(current - actor_m)) - 1e-9


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")  # norms of 1e300 coordinates are inf, as they should be
@settings(max_examples=500, deadline=None)
@given(reported=point, target=point, previous=st.one_of(st.none(), point), actor_m=actor, dt=st.floats(0.0, 1.0))
def test_whatever_is_reported_or_planned_what_may_be_sent_keeps_the_limits(reported, target, previous, actor_m, dt):
    """The loop sends a checked setpoint, or a hold point, or nothing: never a point outside the box or into R_safe."""
    checked = check_setpoint(target, current_m=reported, previous_m=previous, actor_ground_m=actor_m, dt_s=dt, params=PARAMS)
    sent = [checked.setpoint_m] if checked.verdict is not Verdict.HOLD else []
    hold = safe_hold(reported, actor_ground_m=actor_m, params=PARAMS)
    if hold is not None:
        sent.append(hold)
    for q in sent:
        assert LIMITS.contains(q), q
        assert outside_radius_or_moving_out(q, reported, actor_m)
    if not LIMITS.contains(reported):
        assert hold is None, "a hold at an impossible reported position"


@settings(max_examples=300, deadline=None)
@given(reported=point, previous=point, interval_s=st.floats(0.0, 2.0))
def test_a_report_is_trusted_only_when_finite_inside_the_limits_and_no_faster_than_a_vehicle(reported, previous, interval_s):
    problem = LIMITS.report_problem(reported, previous_m=previous, interval_s=interval_s)
    if not problem:
        assert LIMITS.contains(reported, margin_m=LIMITS.report_jitter_m)
        if np.all(np.isfinite(previous)):
            assert np.linalg.norm(reported - previous) <= LIMITS.max_vehicle_speed_mps * interval_s + LIMITS.report_jitter_m


@pytest.mark.parametrize(
    ("lie_ned_m", "fault"),
    [
        ((0.0, 0.0, -60.0), "outside the geofence or altitude limits"),  # a reported climb to 60 m
        ((500.0, 500.0, -2.0), "outside the geofence or altitude limits"),  # a jump far outside the fence
        ((math.nan, math.nan, math.nan), "not finite"),
        ((5.0, 0.0, -2.0), "jumped 5.0 m"),  # an estimator reset inside the fence
    ],
)
def test_an_impossible_report_stops_commanding_and_no_setpoint_ever_leaves_the_limits(lie_ned_m, fault):
    port = free_port()
    limits = VehicleLimits(geofence_m=100.0, min_altitude_m=1.0, max_altitude_m=20.0)
    # ArduCopter: GUIDED holds through the silence; a PX4 silent for over COM_OF_LOSS_T (1 s) returns, and ppacap stays silent then
    with VehicleEmulator(port, autopilot=Autopilot.ARDUPILOT, position_ned_m=(0.0, 0.0, -2.0)) as vehicle:
        with MavlinkDrone(f"udpin:127.0.0.1:{port}", limits=limits) as drone:
            drone.wait_for_position(2.0)
            drone.hold()
            assert wait_until(lambda: drone.link_state is LinkState.COMMANDING)
            vehicle.lie(lie_ned_m, 1.5)
            assert wait_until(lambda: fault in drone.fault, 1.0), drone.fault
            # the lie is not believed (an estimator reset's new position is, once plausible for 1 s: look at once)
            assert np.all(np.isfinite(drone.world_from_drone())) and np.allclose(drone.position_m, [0.0, 0.0, 2.0], atol=0.05)
            during = drone.setpoints_sent
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline:  # the loop keeps asking for holds, as ppacap fly's failsafe does
                drone.hold()
                time.sleep(0.02)
            assert drone.setpoints_sent == during, "setpoints sent while the reported position was implausible"
            assert wait_until(lambda: drone.fault == "", 3.0), "commanding resumes once reports are plausible again"
            drone.hold()
            assert wait_until(lambda: drone.setpoints_sent > during)
            events = " | ".join(drone.events())
            assert fault in events and "commanding again" in events
        targets = [ned.world_from_ned_point(target) for target in vehicle.targets_ned_m]
        assert targets and all(limits.contains(target) for target in targets), "a setpoint outside the limits reached the vehicle"


def test_a_setpoint_outside_the_limits_is_never_sent():
    port = free_port()
    with VehicleEmulator(port) as vehicle, MavlinkDrone(f"udpin:127.0.0.1:{port}", limits=VehicleLimits(max_altitude_m=10.0)) as drone:
        drone.wait_for_position(2.0)
        drone.send_setpoint(Setpoint(position_m=np.array([0.0, 0.0, 60.0]), look_at_m=np.array([5.0, 0.0, 1.0])))
        assert wait_until(lambda: any("refused to send" in event for event in drone.events()))
        drone.hold(np.array([0.0, 0.0, math.nan]))
        time.sleep(0.3)
    assert all(np.all(np.isfinite(t)) and -t[2] <= 10.0 for t in vehicle.targets_ned_m)


def test_a_second_vehicle_on_the_link_is_an_error_unless_the_vehicle_is_named():
    port = free_port()
    with VehicleEmulator(port, system_id=1), VehicleEmulator(port, system_id=7, position_ned_m=(3.0, 0.0, -2.0)) as named:
        with pytest.raises(PpacapError, match=r"more than one vehicle .* \(system ids 1, 7\): choose one with --vehicle-sysid"):
            MavlinkDrone(f"udpin:127.0.0.1:{port}", heartbeat_timeout_s=3.0)
        with MavlinkDrone(f"udpin:127.0.0.1:{port}", vehicle_sysid=7, heartbeat_timeout_s=3.0) as drone:
            drone.wait_for_position(2.0)
            assert np.allclose(drone.position_m, [0.0, 3.0, 2.0], atol=0.05), "the named vehicle's position"
            drone.hold()
            assert wait_until(lambda: named.setpoints_accepted > 0)
            assert wait_until(lambda: any("another vehicle (system id 1)" in event for event in drone.events()), 3.0)


def test_setpoints_go_to_the_vehicle_only_not_to_every_sender():
    """pymavlink's udpin answers every address it heard from; ppacap sends to the vehicle's address only."""
    port = free_port()
    with VehicleEmulator(port), MavlinkDrone(f"udpin:127.0.0.1:{port}") as drone:
        drone.wait_for_position(2.0)
        drone.hold()
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as stranger:
            stranger.bind(("127.0.0.1", 0))
            stranger.settimeout(0.5)
            sender = mavutil_module().mavlink.MAVLink(None, srcSystem=42, srcComponent=1)
            stranger.sendto(sender.heartbeat_encode(6, 8, 0, 0, 0).pack(sender), ("127.0.0.1", port))  # a GCS says hello
            time.sleep(0.5)
            with pytest.raises(TimeoutError):
                stranger.recv(1024)
        assert drone.setpoints_sent > 0


def test_fly_rides_out_a_vehicle_that_reports_nan_and_a_climb_to_60_m(tmp_path):
    """The whole loop: no traceback, nothing sent while the reports are impossible, said on /log and the terminal."""
    import threading

    from ppacap import topics
    from ppacap.artifacts.container import ArtifactReader
    from ppacap.geometry.camera import CameraPreset
    from ppacap.geometry.transforms import transform_from_pose
    from ppacap.live.config import FlightParams, MavlinkConfig, SimCameraConfig
    from ppacap.live.flight import run_flight

    port = free_port()
    params = FlightParams(
        camera_preset=CameraPreset.D435_424, drone=MavlinkConfig(connect=f"udpin:127.0.0.1:{port}"),
        camera=SimCameraConfig(duration_s=8.0, mesh_rate_hz=0.0),
    )  # fmt: skip
    camera, start_ned, yaw_ned = behind_the_actor(params)
    notices: list[str] = []
    with VehicleEmulator(port, autopilot=Autopilot.ARDUPILOT, position_ned_m=start_ned, yaw_ned_rad=yaw_ned) as vehicle:

        def lie_once_engaged() -> None:
            if wait_until(lambda: vehicle.mode == "GUIDED", 20.0):
                time.sleep(0.5)
                vehicle.lie((math.nan, math.nan, math.nan), 1.0)
                time.sleep(2.5)
                north, east, _ = vehicle.position_ned_m
                vehicle.lie((north, east, -60.0), 1.0)

        liar = threading.Thread(target=lie_once_engaged)
        liar.start()
        summary = run_flight(params, tmp_path / "flight.mcap", camera=camera, on_notice=notices.append)
        liar.join()
    limits = params.safety.vehicle_limits()
    targets = [ned.world_from_ned_point(target) for target in vehicle.targets_ned_m]
    assert targets and all(limits.contains(target) for target in targets), "a setpoint outside the limits reached the vehicle"
    assert summary.frames == camera.frame_count
    steps, logs, poses = [], [], []
    for raw in ArtifactReader(tmp_path / "flight.mcap").messages([topics.LOOP_STEP, topics.LOG, topics.DRONE_STATE]):
        message = raw.decode()
        if raw.topic == topics.LOOP_STEP:
            steps.append(message)
        elif raw.topic == topics.LOG:
            logs.append(message.message)
        else:
            poses.append(transform_from_pose(message.pose))
    assert all(np.all(np.isfinite(pose)) for pose in poses)
    text = " | ".join(logs)
    assert "reported position is not finite" in text and "outside the geofence or altitude limits" in text
    assert any("reported position is not finite" in notice for notice in notices)
    silent = [step for step in steps if step.action == "silent"]
    assert silent and all("not commanding" in " ".join(step.reasons) for step in silent)
    actions = [step.action for step in steps]
    last_silent = len(actions) - 1 - actions[::-1].index("silent")
    assert actions[last_silent + 1 :].count("fly") >= 10, "flying resumed once the reports were plausible again"


def test_a_garbage_flood_and_a_spoofer_of_another_system_change_nothing():
    """1,000 datagrams a second of random bytes and LOCAL_POSITION_NED from system 9 claiming 60 m up:
    the vehicle's position, the link and the setpoint stream stay as they were."""
    port = free_port()
    rng = np.random.default_rng(7)
    with VehicleEmulator(port) as vehicle, MavlinkDrone(f"udpin:127.0.0.1:{port}") as drone:
        drone.wait_for_position(2.0)
        drone.hold()
        assert wait_until(lambda: drone.link_state is LinkState.COMMANDING)
        sent = drone.setpoints_sent
        spoofer = mavutil_module().mavlink.MAVLink(None, srcSystem=9, srcComponent=1)
        lie = spoofer.local_position_ned_encode(0, 0.0, 0.0, -60.0, 0.0, 0.0, 0.0).pack(spoofer)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as flood:
            deadline = time.monotonic() + 1.0
            while time.monotonic() < deadline:
                for _ in range(10):
                    flood.sendto(rng.bytes(int(rng.integers(1, 280))), ("127.0.0.1", port))
                flood.sendto(lie, ("127.0.0.1", port))
                time.sleep(0.01)
        assert drone.fault == "" and drone.link_state is LinkState.COMMANDING
        assert np.allclose(drone.position_m, [0.0, 0.0, 2.0], atol=0.05)
        assert drone.setpoints_sent - sent >= 10, "the setpoint stream went on"
    assert all(-target[2] <= 20.0 for target in vehicle.targets_ned_m)
