"""ppacap against the real flight stacks: ArduCopter SITL and PX4 SITL (SIH), when a binary is at hand.

Each test starts the binary its environment variable names (tests/sitl.py; docs/live.md says how
they were built), lets the safety pilot take off and bring the vehicle to the start behind the
simulated actor, and flies the whole loop over MAVLink. Without the variable it skips, saying
how to provide it. Run them with only loopback up, as the stacks listen on every interface:
``unshare -rn sh -c 'ip link set lo up && pytest tests/test_sitl.py'``.
"""

from __future__ import annotations

import math

import pytest
from sitl import Pilot, start_arducopter, start_px4
from test_mavlink import behind_the_actor, wait_until

from ppacap.backends.mavlink.link import LinkState, MavlinkDrone
from ppacap.geometry.camera import CameraPreset
from ppacap.live.config import FlightParams, MavlinkConfig, SimCameraConfig
from ppacap.live.flight import run_flight

STACKS = {"ardupilot": start_arducopter, "px4": start_px4}


@pytest.fixture(params=sorted(STACKS))
def stack(request, tmp_path):
    """A running SITL, its pilot connected: stopped at the end whatever happened."""
    sitl = STACKS[request.param](tmp_path)
    try:
        pilot = Pilot(sitl.pilot_url, timeout_s=60.0)
        try:
            yield sitl, pilot
        finally:
            pilot.close()
    finally:
        sitl.stop()


def test_the_loop_flies_a_real_flight_stack_and_hands_it_back_holding(stack, tmp_path):
    """Pilot: arm, take off to 2 m, fly to the start facing the actor. ppacap: engage, fly 20 s, hand back holding (PX4 Hold, ArduCopter BRAKE)."""
    sitl, pilot = stack
    params = FlightParams(
        camera_preset=CameraPreset.D435_424, drone=MavlinkConfig(connect=sitl.ppacap_url, heartbeat_timeout_s=20.0),
        camera=SimCameraConfig(duration_s=20.0, mesh_rate_hz=0.0),
    )  # fmt: skip
    camera, start_ned, yaw_ned = behind_the_actor(params)
    pilot.arm()
    pilot.take_off(2.0)
    pilot.fly_to(start_ned, yaw_ned, hold_mode="LOITER" if pilot.px4 else None)
    notices: list[str] = []
    summary = run_flight(params, tmp_path / "flight.mcap", camera=camera, on_notice=notices.append)
    text = " | ".join(notices)
    offboard = "OFFBOARD" if pilot.px4 else "GUIDED"
    assert f"vehicle in {offboard}: commanding" in text
    assert summary.frames == camera.frame_count
    # PX4 keeps up with the walker through the velocity feed-forward; ArduCopter, sent position targets
    # only (its GUIDED would fly on along a velocity after a link loss), falls behind: docs/live.md
    assert summary.actor_in_view >= (0.8 if pilot.px4 else 0.05), summary
    assert summary.min_range_m >= params.safety.safe_radius_m - 0.5, summary
    assert wait_until(lambda: pilot.state.mode == ("LOITER" if pilot.px4 else "BRAKE"), 5.0), pilot.state.mode
    assert pilot.state.armed and -pilot.state.position_ned_m[2] > 1.0, "handed back in the air"


def test_after_the_offboard_link_dies_ppacap_stays_silent_through_the_autopilots_failsafe(stack):
    """ppacap stops (here: closes without a word, as a killed process); a PX4 returns (RTL, MAV_STATE_CRITICAL),
    ArduCopter holds its last GUIDED target. A new ppacap in PX4's failsafe sends nothing, so PX4 stays in RTL."""
    sitl, pilot = stack
    pilot.arm()
    pilot.take_off(2.0)
    pilot.fly_to((0.0, -4.0, -2.0), math.pi / 2, hold_mode="LOITER" if pilot.px4 else None)
    drone = MavlinkDrone(sitl.ppacap_url, heartbeat_timeout_s=20.0)
    drone.wait_for_position(10.0)
    drone.hold()
    assert wait_until(lambda: drone.link_state is LinkState.COMMANDING, 20.0)
    drone._stop.set()  # the I/O thread stops mid-stream: no hold, no LOITER, as after SIGKILL
    drone._thread.join(timeout=5.0)
    drone._connection.close()
    if pilot.px4:
        assert wait_until(lambda: pilot.state.mode == "RTL", 5.0), pilot.state.mode
        again = MavlinkDrone(sitl.ppacap_url, heartbeat_timeout_s=20.0)
        try:
            again.wait_for_position(10.0)
            again.hold()
            assert wait_until(lambda: again.link_state is LinkState.FAILSAFE, 5.0), again.link_state
            sent = again.setpoints_sent
            assert not wait_until(lambda: pilot.state.mode == "OFFBOARD", 3.0), "PX4 went back to OFFBOARD"
            assert again.setpoints_sent == sent
        finally:
            again.close()
    else:
        held = pilot.state.position_ned_m.copy()
        assert not wait_until(lambda: pilot.state.mode != "GUIDED", 5.0), pilot.state.mode
        assert abs(pilot.state.position_ned_m - held).max() < 0.5, "GUIDED holds the last target"
