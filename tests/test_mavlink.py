"""The MAVLink backend against the vehicle emulator on 127.0.0.1: real MAVLink 2 through pymavlink."""

from __future__ import annotations

import math
import socket
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ppacap.backends.drone import DroneBackend, Setpoint
from ppacap.backends.mavlink import ned
from ppacap.backends.mavlink.emulator import Autopilot, Failsafes, Rc, Start, VehicleEmulator
from ppacap.backends.mavlink.link import Engage, LinkState, MavlinkDrone, load_signing_key, mavutil_module
from ppacap.errors import PpacapError
from ppacap.messages.images import decode_mask

KEY = bytes(range(32))


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def wait_until(condition, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.02)
    return condition()


def behind_the_actor(params):
    """The sim camera of a flight and the emulator's start there (NED position, yaw): where the operator brings the vehicle."""
    from ppacap.planning.follow import follow_setpoint

    camera = params.camera.open(params, realtime=True)
    first = camera.actor_truth()
    start = follow_setpoint(first.xy_m, first.yaw_rad, 0.0, params.follow)
    view = start.look_at_m - start.position_m
    return camera, tuple(ned.ned_from_world_point(start.position_m)), ned.ned_yaw_from_world(math.atan2(view[1], view[0]))


angles = st.floats(-math.pi, math.pi)
coordinates = st.floats(-1e3, 1e3)


@settings(max_examples=200, deadline=None)
@given(st.tuples(coordinates, coordinates, coordinates), angles)
def test_ned_conversions_round_trip(point, yaw):
    assert np.allclose(ned.ned_from_world_point(ned.world_from_ned_point(point)), point)
    assert math.isclose(math.remainder(ned.ned_yaw_from_world(ned.world_yaw_from_ned(yaw)) - yaw, 2 * math.pi), 0.0, abs_tol=1e-9)


@settings(max_examples=200, deadline=None)
@given(angles, st.floats(-1.4, 1.4), angles)
def test_world_from_drone_is_a_rotation_whose_forward_axis_has_the_world_yaw(roll, pitch, yaw):
    pose = ned.world_from_drone(np.zeros(3), roll, pitch, yaw)
    rotation = pose[:3, :3]
    assert np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(rotation), 1.0)
    forward = rotation[:, 0]
    if math.hypot(forward[0], forward[1]) > 1e-3:
        assert math.isclose(
            math.remainder(math.atan2(forward[1], forward[0]) - ned.world_yaw_from_ned(yaw), 2 * math.pi), 0.0, abs_tol=1e-6
        )


def test_ned_axes_map_to_the_documented_world_axes():
    north, east, down = np.eye(3)
    assert ned.world_from_ned_point(north).tolist() == [0.0, 1.0, 0.0]  # north is world +y
    assert ned.world_from_ned_point(east).tolist() == [1.0, 0.0, 0.0]  # east is world +x
    assert ned.world_from_ned_point(down).tolist() == [0.0, 0.0, -1.0]
    assert math.isclose(ned.world_yaw_from_ned(0.0), math.pi / 2)  # facing north
    level = ned.world_from_drone(np.array([1.0, 2.0, -3.0]), 0.0, 0.0, math.pi / 2)  # facing east, 3 m up
    assert np.allclose(level[:3, 3], [2.0, 1.0, 3.0])
    assert np.allclose(level[:3, :3], np.eye(3), atol=1e-12)  # FLU facing east is the world frame itself
    assert np.allclose(ned.world_from_drone(np.zeros(3), math.radians(10), 0.0, math.pi / 2)[:3, 2][1], -math.sin(math.radians(10)))


def test_pymavlink_speaks_mavlink_2():
    assert mavutil_module().mavlink.WIRE_PROTOCOL_VERSION == "2.0"


def test_signing_key_files(tmp_path):
    (tmp_path / "hex").write_text(KEY.hex() + "\n")
    (tmp_path / "raw").write_bytes(KEY)
    (tmp_path / "short").write_text("abc")
    assert load_signing_key(tmp_path / "hex") == KEY == load_signing_key(tmp_path / "raw")
    with pytest.raises(PpacapError, match="64 hex digits or 32 raw bytes"):
        load_signing_key(tmp_path / "short")
    with pytest.raises(PpacapError, match="cannot read"):
        load_signing_key(tmp_path / "missing")


def test_no_vehicle_is_a_clear_error_after_the_timeout():
    """The wait for a heartbeat ends at the timeout (the bound only catches a wait that never ends)."""
    start = time.monotonic()
    with pytest.raises(PpacapError, match="no heartbeat from a vehicle"):
        MavlinkDrone(f"udpin:127.0.0.1:{free_port()}", heartbeat_timeout_s=0.5)
    assert 0.5 <= time.monotonic() - start < 60.0


@pytest.mark.parametrize("autopilot", [Autopilot.PX4, Autopilot.ARDUPILOT])
def test_setpoints_stream_engage_the_right_mode_and_are_followed_in_the_world_frame(autopilot):
    port = free_port()
    with VehicleEmulator(port, autopilot=autopilot, position_ned_m=(0.0, 0.0, -2.0)) as vehicle:
        with MavlinkDrone(f"udpin:127.0.0.1:{port}", heartbeat_timeout_s=5.0) as drone:
            drone.wait_for_position(2.0)
            assert isinstance(drone, DroneBackend)
            assert np.allclose(drone.position_m, [0.0, 0.0, 2.0])
            drone.send_setpoint(Setpoint(position_m=np.array([3.0, 1.0, 2.5]), look_at_m=np.array([3.0, 11.0, 1.0])))
            assert wait_until(lambda: drone.link_state is LinkState.COMMANDING)
            assert vehicle.mode == vehicle.offboard_mode
            # the mode table came from the heartbeat: ArduCopter GUIDED is 4 (not PX4's OFFBOARD number)
            expected = (29.0, 6.0) if autopilot is Autopilot.PX4 else (1.0, 4.0)
            assert vehicle.mode_requests == [expected]
            assert wait_until(lambda: np.allclose(drone.position_m, [3.0, 1.0, 2.5], atol=0.05), 15.0)
            assert np.allclose(vehicle.position_ned_m, [1.0, 3.0, -2.5], atol=0.05)  # north 1, east 3, 2.5 up
            assert wait_until(lambda: abs(ned.world_yaw_from_ned(vehicle.yaw_ned_rad) - math.pi / 2) < 0.02)  # looking north
            state = drone.state(123)
            assert state.mode == vehicle.offboard_mode and state.source.name == "MAVLINK"
        hold = "LOITER" if autopilot is Autopilot.PX4 else "BRAKE"  # ArduCopter's LOITER flies the RC throttle
        assert wait_until(lambda: vehicle.mode == hold)  # closing hands the vehicle to its hold mode


def test_setpoints_stream_at_least_10_hz_before_and_while_engaged():
    port = free_port()
    with VehicleEmulator(port) as vehicle, MavlinkDrone(f"udpin:127.0.0.1:{port}", engage=Engage.OPERATOR) as drone:
        drone.wait_for_position(2.0)
        drone.hold()
        time.sleep(2.0)
        before = vehicle.setpoints_accepted
        assert drone.link_state is LinkState.STREAMING and vehicle.mode == "LOITER" and vehicle.mode_requests == []
        assert before >= 2.0 * 10
        vehicle.set_mode("OFFBOARD")  # the operator engages
        assert wait_until(lambda: drone.link_state is LinkState.COMMANDING)
        time.sleep(1.0)
        assert vehicle.setpoints_accepted - before >= 10


def test_a_dropped_link_stops_commanding_and_ppacap_stays_silent_through_px4s_failsafe():
    """PX4's offboard loss is a Return (no RC), reported MAV_STATE_CRITICAL; a stream would put it back in
    OFFBOARD by itself, so ppacap sends nothing until the operator takes over, then streams and waits for OFFBOARD."""
    port = free_port()
    with (
        VehicleEmulator(port, autopilot=Autopilot.PX4, position_ned_m=(0.0, -4.0, -2.0), offboard_loss_s=0.5) as vehicle,
        MavlinkDrone(f"udpin:127.0.0.1:{port}", link_timeout_s=1.5) as drone,
    ):
        drone.wait_for_position(2.0)
        drone.hold()
        assert wait_until(lambda: drone.link_state is LinkState.COMMANDING)
        vehicle.drop_link(3.0)
        assert wait_until(lambda: drone.link_state is LinkState.LOST, 2.0)
        sent = drone.setpoints_sent
        time.sleep(1.0)
        assert drone.setpoints_sent == sent, "setpoints sent while the link was lost"
        assert wait_until(lambda: drone.link_state is LinkState.FAILSAFE, 4.0), drone.link_state
        time.sleep(1.0)
        assert vehicle.mode == "RTL" and vehicle.failsafe == "offboard loss", "ppacap's stream ended the failsafe"
        assert drone.setpoints_sent == sent and drone.fault == "vehicle failsafe (RTL)"
        assert len(vehicle.mode_requests) == 1
        events = " | ".join(drone.events())
        assert "heartbeat lost" in events and "link back, vehicle in a failsafe (RTL): setpoints stopped" in events
        vehicle.set_mode("LOITER")  # the operator takes over: the failsafe ends
        assert wait_until(lambda: drone.link_state is LinkState.STREAMING, 3.0)
        assert "waiting for the operator to select OFFBOARD" in " | ".join(drone.events())
        drone.send_setpoint(Setpoint(position_m=np.array([2.0, 0.0, 2.0]), look_at_m=np.array([10.0, 0.0, 1.0])))
        assert wait_until(lambda: drone.setpoints_sent > sent)
        vehicle.set_mode("OFFBOARD")
        assert wait_until(lambda: drone.link_state is LinkState.COMMANDING)
        assert wait_until(lambda: np.allclose(drone.position_m, [2.0, 0.0, 2.0], atol=0.05), 15.0)


def test_the_emulated_px4_returns_to_offboard_when_setpoints_stream_again_in_its_failsafe():
    """What PX4 SITL did after a 3 s link loss, and why ppacap is silent in a failsafe: its user's intention stays OFFBOARD."""
    port = free_port()
    mavutil = mavutil_module()
    with VehicleEmulator(port, offboard_loss_s=0.5) as vehicle:
        link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=191)
        try:
            assert link.wait_heartbeat(timeout=5.0) is not None

            def stream(seconds: float) -> None:
                end = time.monotonic() + seconds
                while time.monotonic() < end:
                    link.mav.set_position_target_local_ned_send(0, 1, 1, 1, 2552, 0.0, 0.0, -2.0, 0, 0, 0, 0, 0, 0, 0.0, 0)
                    time.sleep(0.05)

            stream(0.3)
            link.mav.command_long_send(1, 1, 176, 0, 29, 6, 0, 0, 0, 0, 0)  # OFFBOARD
            stream(0.5)
            assert vehicle.mode == "OFFBOARD"
            assert wait_until(lambda: vehicle.mode == "RTL", 2.0) and vehicle.failsafe == "offboard loss"
            statuses = [link.recv_match(type="HEARTBEAT", blocking=True, timeout=1.5) for _ in range(2)]
            assert statuses[-1] is not None and statuses[-1].system_status == mavutil.mavlink.MAV_STATE_CRITICAL
            stream(0.3)
            assert vehicle.mode == "OFFBOARD" and not vehicle.failsafe, "back in OFFBOARD without being asked"
        finally:
            link.close()


@pytest.mark.parametrize("autopilot", [Autopilot.PX4, Autopilot.ARDUPILOT])
def test_streams_acks_and_refusals_are_the_real_stacks(autopilot):
    """PX4 streams position and attitude unasked and acknowledges twice; ArduCopter sends only heartbeats until
    SET_MESSAGE_INTERVAL; a refused mode is TEMPORARILY_REJECTED (PX4) or FAILED (ArduPilot)."""
    port = free_port()
    mavutil = mavutil_module()
    mavlink = mavutil.mavlink
    with VehicleEmulator(port, autopilot=autopilot):
        link = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=191)
        try:
            seen: list[str] = []
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                message = link.recv_match(blocking=True, timeout=0.1)
                if message is not None:
                    seen.append(message.get_type())
            unasked = "LOCAL_POSITION_NED" in seen and "ATTITUDE" in seen
            assert unasked is (autopilot is Autopilot.PX4) and "HEARTBEAT" in seen
            link.mav.command_long_send(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 32, 1e6 / 10, 0, 0, 0, 0, 0)
            link.mav.command_long_send(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, 1, 99, 0, 0, 0, 0, 0)  # no such mode
            acks, positions = [], 0
            end = time.monotonic() + 1.5
            while time.monotonic() < end:
                message = link.recv_match(blocking=True, timeout=0.1)
                if message is not None and message.get_type() == "COMMAND_ACK":
                    acks.append((message.command, message.result))
                positions += message is not None and message.get_type() == "LOCAL_POSITION_NED"
            refused = mavlink.MAV_RESULT_TEMPORARILY_REJECTED if autopilot is Autopilot.PX4 else mavlink.MAV_RESULT_FAILED
            copies = 2 if autopilot is Autopilot.PX4 else 1
            assert (
                acks
                == [(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAV_RESULT_ACCEPTED)] * copies
                + [(mavlink.MAV_CMD_DO_SET_MODE, refused)] * copies
            )
            assert 8 <= positions <= 20, "LOCAL_POSITION_NED at the asked 10 Hz"
        finally:
            link.close()


@pytest.mark.parametrize("autopilot", [Autopilot.PX4, Autopilot.ARDUPILOT])
def test_the_safety_pilot_flies_the_emulated_vehicle_as_the_real_one(autopilot):
    """The steps tests/sitl.py takes against SITL: arming refused until the estimator is ready, then arm,
    take off (PX4: an altitude above sea level; ArduCopter: a height, in GUIDED), fly to the start, hold."""
    from sitl import Pilot

    port = free_port()
    with VehicleEmulator(port, autopilot=autopilot, start=Start.LANDED, ready_s=2.0) as vehicle:
        pilot = Pilot(f"udpin:127.0.0.1:{port}", timeout_s=5.0)
        try:
            assert not vehicle.armed and vehicle.mode == ("LOITER" if autopilot is Autopilot.PX4 else "STABILIZE")
            armed_s = pilot.arm(timeout_s=10.0)
            refusals = ("Arming denied", "Mode change failed: GUIDED requires position")  # ArduCopter is armed in GUIDED
            assert armed_s >= 1.5 and any(text.startswith(refusals) for text in vehicle.texts), vehicle.texts
            pilot.take_off(2.0)
            assert -vehicle.position_ned_m[2] == pytest.approx(2.0, abs=0.3)
            pilot.fly_to((0.0, -4.0, -2.0), math.pi / 2, hold_mode="LOITER")
            assert vehicle.mode == "LOITER" and np.allclose(vehicle.position_ned_m, [0.0, -4.0, -2.0], atol=0.25)
        finally:
            pilot.close()


def test_setpoints_carry_their_velocity_to_px4_only():
    """PX4 takes the velocity as a feed-forward; ArduCopter's GUIDED would move the target by it for 3 s after a link loss."""
    for autopilot in (Autopilot.PX4, Autopilot.ARDUPILOT):
        port = free_port()
        with VehicleEmulator(port, autopilot=autopilot) as vehicle, MavlinkDrone(f"udpin:127.0.0.1:{port}") as drone:
            drone.wait_for_position(2.0)
            for step in range(10):  # setpoints moving east at 1 m/s, 10 Hz
                drone.send_setpoint(Setpoint(position_m=np.array([0.1 * step, 0.0, 2.0]), look_at_m=np.array([10.0, 0.0, 1.0])))
                time.sleep(0.1)
            assert wait_until(lambda: vehicle.setpoints_accepted > 10)
            velocity = vehicle._target_velocity
            if autopilot is Autopilot.PX4:
                assert velocity[1] == pytest.approx(1.0, abs=0.5) and velocity[0] == velocity[2] == 0.0  # NED: east, horizontal only
            else:
                assert not np.any(velocity)


def test_ardupilot_is_handed_to_brake_as_its_loiter_without_an_rc_descends():
    """ArduCopter SITL handed to LOITER, no RC, descended and hit the ground: ppacap hands ArduPilot to BRAKE."""
    port = free_port()
    with VehicleEmulator(port, autopilot=Autopilot.ARDUPILOT, rc=Rc.NONE) as vehicle:
        with MavlinkDrone(f"udpin:127.0.0.1:{port}") as drone:
            drone.wait_for_position(2.0)
            drone.hold()
            assert wait_until(lambda: drone.link_state is LinkState.COMMANDING)
            assert drone.hand_off_mode == "BRAKE"
        assert wait_until(lambda: vehicle.mode == "BRAKE")
        time.sleep(1.0)
        assert vehicle.mode_requests == [(1.0, 17.0)], "the vehicle was in GUIDED from the start: only BRAKE was asked for"
        assert vehicle.position_ned_m[2] == pytest.approx(-2.0, abs=0.05), "BRAKE holds"
        vehicle.set_mode("LOITER")
        assert wait_until(lambda: vehicle.position_ned_m[2] > -0.05, 3.0), "LOITER at the throttle's minimum: down"


def test_ardupilot_guided_never_times_out_and_its_gcs_failsafe_returns():
    """GUIDED holds the last target through a link loss; with FS_GCS_ENABLE the lost GCS heartbeat (ppacap's,
    system id 255) is an RTL, which clears when it is back; the vehicle never goes back to GUIDED by itself."""
    port = free_port()
    with (
        VehicleEmulator(port, autopilot=Autopilot.ARDUPILOT) as vehicle,
        MavlinkDrone(f"udpin:127.0.0.1:{port}", link_timeout_s=1.5) as drone,
    ):
        drone.wait_for_position(2.0)
        drone.hold()
        assert wait_until(lambda: drone.link_state is LinkState.COMMANDING)
        vehicle.drop_link(3.0)
        time.sleep(3.5)
        assert vehicle.mode == "GUIDED" and not vehicle.failsafe
        assert wait_until(lambda: drone.link_state is LinkState.COMMANDING, 3.0), "back in GUIDED: commanding again"
    port = free_port()
    failsafes = Failsafes(gcs_loss_s=1.0)
    with (
        VehicleEmulator(port, autopilot=Autopilot.ARDUPILOT, failsafes=failsafes) as vehicle,
        MavlinkDrone(f"udpin:127.0.0.1:{port}", link_timeout_s=1.5) as drone,
    ):
        drone.wait_for_position(2.0)
        drone.hold()
        assert wait_until(lambda: drone.link_state is LinkState.COMMANDING)
        vehicle.drop_link(3.0)
        assert wait_until(lambda: vehicle.mode == "RTL", 3.0) and vehicle.failsafe == "GCS loss"
        assert wait_until(lambda: not vehicle.failsafe, 4.0), "the GCS heartbeat is back: the failsafe clears"
        assert wait_until(lambda: drone.link_state is LinkState.STREAMING, 3.0)
        time.sleep(1.0)
        assert vehicle.mode == "RTL" and len(vehicle.mode_requests) == 1, "nobody asked for GUIDED again"
        # said once the link and the failsafe have both cleared, whichever clears last
        assert "vehicle in RTL; waiting for the operator to select GUIDED" in " | ".join(drone.events())


def test_signing_refuses_a_spoofed_unsigned_setpoint_and_a_wrong_key():
    port = free_port()
    with VehicleEmulator(port, signing_key=KEY) as vehicle, MavlinkDrone(f"udpin:127.0.0.1:{port}", signing_key=KEY) as drone:
        drone.wait_for_position(2.0)
        drone.hold()
        assert wait_until(lambda: drone.link_state is LinkState.COMMANDING)
        accepted = vehicle.setpoints_accepted
        spoofer = mavutil_module().mavlink_connection(f"udpout:127.0.0.1:{vehicle.local_port}", source_system=255, source_component=1)
        rejected = vehicle.signing_rejected
        for _ in range(20):  # fly it away to the north: must be ignored
            spoofer.mav.set_position_target_local_ned_send(0, 1, 1, 1, 3576, 50.0, 0.0, -10.0, 0, 0, 0, 0, 0, 0, 0.0, 0)
            time.sleep(0.02)
        spoofer.close()
        assert wait_until(lambda: vehicle.signing_rejected >= rejected + 20, 2.0)
        assert vehicle.setpoints_accepted > accepted  # the signed stream still arrives
        time.sleep(0.3)
        assert np.allclose(vehicle.position_ned_m, [0.0, 0.0, -2.0], atol=0.05)
    port = free_port()
    with VehicleEmulator(port, signing_key=KEY), pytest.raises(PpacapError, match="had no valid signature"):
        MavlinkDrone(f"udpin:127.0.0.1:{port}", signing_key=bytes(32), heartbeat_timeout_s=1.5)


def test_fly_over_mavlink_follows_the_actor_and_rides_out_a_dropped_link(tmp_path):
    """The whole loop on the emulated vehicle: sim camera rendering from the MAVLink-reported pose."""
    import threading

    from ppacap import topics
    from ppacap.artifacts.container import ArtifactReader
    from ppacap.geometry.camera import CameraPreset
    from ppacap.live.config import FlightParams, MavlinkConfig, SimCameraConfig
    from ppacap.live.flight import run_flight

    port = free_port()
    params = FlightParams(
        camera_preset=CameraPreset.D435_424, drone=MavlinkConfig(connect=f"udpin:127.0.0.1:{port}", link_timeout_s=1.5),
        camera=SimCameraConfig(duration_s=8.0, mesh_rate_hz=0.0),
    )  # fmt: skip
    camera, start_ned, yaw_ned = behind_the_actor(params)
    with VehicleEmulator(port, autopilot=Autopilot.ARDUPILOT, position_ned_m=start_ned, yaw_ned_rad=yaw_ned) as vehicle:

        def drop_once_engaged() -> None:
            if wait_until(lambda: vehicle.mode == "GUIDED", 20.0):
                time.sleep(1.5)
                vehicle.drop_link(2.0)

        dropper = threading.Thread(target=drop_once_engaged)
        dropper.start()
        summary = run_flight(params, tmp_path / "flight.mcap", camera=camera)
        dropper.join()
    assert summary.frames == camera.frame_count
    assert summary.min_distance_m >= params.safety.safe_radius_m - 0.3
    reader = ArtifactReader(tmp_path / "flight.mcap")
    steps, logs, sources, in_view = [], [], set(), {}
    for raw in reader.messages([topics.LOOP_STEP, topics.LOG, topics.DRONE_STATE, topics.MASK]):
        message = raw.decode()
        if raw.topic == topics.LOOP_STEP:
            steps.append((raw.log_time_ns, message.action))
        elif raw.topic == topics.LOG:
            logs.append(message.message)
        elif raw.topic == topics.MASK:
            in_view[raw.log_time_ns] = decode_mask(message).mean() > 0.0
        else:
            sources.add(message.source.name)
    assert not reader.report.truncated and sources == {"MAVLINK"}
    # While the link is down (2 s of the 8) the vehicle holds and the actor walks on. The emulated
    # vehicle is as slow as PX4 and ArduCopter (a target 1 m ahead, the step limit, moves it at
    # under 1 m/s), so the walking actor draws away and shrinks below the 1 % of pixels the flight
    # counts as in view; the loop keeps it in the image before the drop and in the last second.
    actions = [action for _, action in steps]
    first_silent, last_silent = actions.index("silent"), len(actions) - 1 - actions[::-1].index("silent")
    before = [in_view[stamp_ns] for stamp_ns, action in steps[:first_silent] if action == "fly"]
    assert len(before) >= 15 and all(before), "the actor in the image while the loop flies, before the drop"
    assert all(in_view[stamp_ns] for stamp_ns, _ in steps[-15:]), "the actor in the image after the link came back"
    text = " | ".join(logs)
    assert "vehicle in GUIDED: commanding" in text and "heartbeat lost" in text and "link back, vehicle in GUIDED" in text
    assert "fly" in actions[:first_silent] and actions[last_silent + 1 :].count("fly") >= 15, (
        "flying did not resume after the link came back"
    )


def test_fly_command_errors_are_one_clean_line(tmp_path):
    from test_cli import assert_clean_error, run

    out = str(tmp_path / "x.mcap")
    assert_clean_error(
        run("fly", "--drone", "mavlink", "--connect", f"udpin:127.0.0.1:{free_port()}", "--heartbeat-timeout-s", "0.5", "-o", out),
        "no heartbeat from a vehicle",
    )
    assert_clean_error(run("fly", "--camera", "realsense", "-o", out), "needs --drone mavlink")
    real_camera = ("fly", "--drone", "mavlink", "--camera", "realsense", "--connect", f"udpin:127.0.0.1:{free_port()}")
    assert_clean_error(run(*real_camera, "--heartbeat-timeout-s", "0.5", "-o", out), "no heartbeat")  # detects with pose: on to the vehicle
    assert_clean_error(
        run("fly", "--drone", "mavlink", "--signing-key", str(tmp_path / "none.key"), "-o", out), "cannot read the signing key"
    )
    assert_clean_error(
        run("fly", "--drone", "mavlink", "--connect", "nonsense:1:2:3", "--heartbeat-timeout-s", "0.5", "-o", out), "nonsense"
    )
