"""Acquisition: a vehicle that starts facing away from the actor holds and says so, or yaws in place to find it."""

from __future__ import annotations

import dataclasses
import itertools
import math

import numpy as np
import pytest

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.backends.drone import CAMERA_OFFSET_M, drone_from_camera
from ppacap.geometry.camera import CameraPreset
from ppacap.geometry.transforms import make_transform, matrix_from_quat, quat_from_yaw, transform_from_pose, wrap_angle, yaw_from_matrix
from ppacap.live.acquire import Acquire, AcquireParams, Acquisition
from ppacap.live.config import FlightParams, SimCameraConfig, SimDroneConfig
from ppacap.live.flight import run_flight
from ppacap.live.loop import StepResult
from ppacap.live.safety import Action, SafetyParams
from ppacap.sim.drone import SimDrone

RATE_HZ = 15.0


def faced_away(duration_s: float, acquire: AcquireParams) -> FlightParams:
    return FlightParams(
        camera=SimCameraConfig(duration_s=duration_s, mesh_rate_hz=0.0), camera_preset=CameraPreset.D435_424,
        drone=SimDroneConfig(start_yaw_offset_rad=math.pi), acquire=acquire,
    )  # fmt: skip


def read(path):
    """Per frame: (stamp_ns, LoopStep, drone position, drone yaw), and the /log lines as (stamp_ns, text)."""
    steps, states, logs = {}, {}, []
    for raw in ArtifactReader(path).messages([topics.LOOP_STEP, topics.DRONE_STATE, topics.LOG]):
        message = raw.decode()
        if raw.topic == topics.LOOP_STEP:
            steps[raw.log_time_ns] = message
        elif raw.topic == topics.DRONE_STATE:
            pose = transform_from_pose(message.pose)
            states[raw.log_time_ns] = (pose[:3, 3], float(yaw_from_matrix(pose[:3, :3])))
        else:
            logs.append((raw.log_time_ns, message.message))
    frames = [(stamp, steps[stamp], *states[stamp]) for stamp in sorted(steps)]
    return frames, logs


@pytest.fixture
def sent(monkeypatch):
    """Every setpoint the simulated drone is sent, in order (the one that places it at the start first)."""
    setpoints = []
    original = SimDrone.send_setpoint

    def record(self, setpoint):
        setpoints.append(setpoint)
        original(self, setpoint)

    monkeypatch.setattr(SimDrone, "send_setpoint", record)
    return setpoints


def heading(setpoint) -> float:
    view = setpoint.look_at_m - setpoint.position_m
    return math.atan2(view[1], view[0])


def test_facing_away_with_hold_never_engages_and_says_so_once_a_second(tmp_path, body):
    notices: list[str] = []
    summary = run_flight(faced_away(2.5, AcquireParams()), tmp_path / "hold.mcap", on_notice=notices.append)
    frames, logs = read(tmp_path / "hold.mcap")
    assert summary.actor_in_view == 0.0 and len(frames) == summary.frames
    assert all(step.action == "hold" and step.reasons == ["no actor track"] for _, step, _, _ in frames)
    start, start_yaw = frames[0][2], frames[0][3]
    assert abs(wrap_angle(start_yaw - math.pi)) < 1e-9, "the drone starts facing away from the actor (it is at +x)"
    assert all(np.allclose(position, start, atol=1e-9) and abs(yaw - start_yaw) < 1e-9 for _, _, position, yaw in frames), (
        "a hold neither moves nor turns"
    )
    said = [(stamp, text) for stamp, text in logs if text.startswith("actor not in view")]
    assert [text for _, text in said] == ["actor not in view: holding"] * 3  # at 0, 1 and 2 s of the 2.5 s flight
    assert said[0][0] == frames[0][0]
    gaps_s = np.diff([stamp for stamp, _ in said]) / 1e9
    assert np.all(gaps_s >= 1.0) and np.all(gaps_s < 1.0 + 1.5 / RATE_HZ), "once a second, not more, not less"
    assert [text for text in notices if text.startswith("actor")] == [text for _, text in said], "the terminal hears what /log holds"


def test_the_yaw_search_turns_in_place_within_its_rate_finds_the_actor_and_hands_over(tmp_path, body, sent):
    acquire = AcquireParams(mode=Acquire.YAW_SEARCH, yaw_rate_radps=1.0, search_s=10.0)
    notices: list[str] = []
    summary = run_flight(faced_away(4.0, acquire), tmp_path / "search.mcap", on_notice=notices.append)
    frames, _ = read(tmp_path / "search.mcap")
    searching = [frame for frame in frames if any(reason.startswith("yaw search") for reason in frame[1].reasons)]
    assert frames[: len(searching)] == searching, "the search runs from the first frame until the actor is found"
    assert 1.5 < len(searching) / RATE_HZ < 3.0, "turning about 2.5 rad at 1 rad/s finds the actor (34 degrees off axis)"
    commanded = sent[1 : 1 + len(searching)]
    assert all(np.array_equal(setpoint.position_m, commanded[0].position_m) for setpoint in commanded), "it never translates"
    assert np.allclose(commanded[0].position_m, sent[0].position_m, atol=1e-9), "from where the drone was placed"
    headings = [heading(setpoint) for setpoint in sent[: 1 + len(searching)]]  # from the start's
    turns = np.array([wrap_angle(b - a) for a, b in itertools.pairwise(headings)])
    assert np.all(turns > 0) and np.all(turns <= acquire.yaw_rate_radps / RATE_HZ + 1e-9), "counter-clockwise within the rate"
    flown_turns = np.array([wrap_angle(b[3] - a[3]) for a, b in itertools.pairwise(searching)])
    assert np.all(np.abs(flown_turns) <= acquire.yaw_rate_radps / RATE_HZ + 1e-9)
    assert all(np.allclose(position, frames[0][2], atol=1e-9) for _, _, position, _ in searching)
    after = frames[len(searching) :]
    assert sum(step.action == "fly" for _, step, _, _ in after) >= 0.9 * len(after), "the loop takes over"
    assert any(text.startswith("actor in view after") for text in notices)
    assert summary.frames == len(frames)


def test_a_search_that_finds_nothing_holds_after_its_time_limit(tmp_path, body, sent):
    acquire = AcquireParams(mode=Acquire.YAW_SEARCH, yaw_rate_radps=0.5, search_s=1.0)
    notices: list[str] = []
    run_flight(faced_away(2.5, acquire), tmp_path / "nothing.mcap", on_notice=notices.append)
    frames, _ = read(tmp_path / "nothing.mcap")
    searching = [frame for frame in frames if any(reason.startswith("yaw search") for reason in frame[1].reasons)]
    assert len(searching) == acquire.search_s * RATE_HZ and frames[: len(searching)] == searching
    held = frames[len(searching) :]
    assert all(step.action == "hold" and step.reasons == ["no actor track"] for _, step, _, _ in held)
    turned = wrap_angle(held[-1][3] - frames[0][3])
    assert 0.9 * acquire.yaw_rate_radps * acquire.search_s < turned <= acquire.yaw_rate_radps * acquire.search_s + 1e-9
    assert all(abs(yaw - held[0][3]) < 1e-9 for _, _, _, yaw in held), "then it holds its heading"
    assert all(np.allclose(position, frames[0][2], atol=1e-9) for _, _, position, _ in frames), "and its position, throughout"
    assert all(np.allclose(setpoint.position_m, sent[0].position_m, atol=1e-9) for setpoint in sent)
    ended = notices.index("actor not in view: the yaw search found nothing in 1 s: holding")
    assert notices[ended + 1 :].count("actor not in view: holding") == 1, "and keeps saying so (once more in the last 1.5 s)"


def test_the_search_stops_where_turning_would_break_a_safety_limit():
    """Beside the geofence the camera, 10 cm ahead of the drone's centre, would cross it as the drone turns: the search holds there."""
    safety = SafetyParams(geofence_m=10.0)
    acquisition = Acquisition(AcquireParams(mode=Acquire.YAW_SEARCH, yaw_rate_radps=1.0), safety=safety)
    drone_m, yaw = np.array([9.95, 0.0, 2.0]), -math.pi / 2  # facing -y, the fence 5 cm behind the drone at +x
    positions, notices = [], []
    for frame in range(60):
        world_from_drone = make_transform(matrix_from_quat(quat_from_yaw(yaw)), drone_m)
        world_from_camera = world_from_drone @ drone_from_camera(0.0)
        hold = StepResult(Action.HOLD, world_from_camera[:3, 3].copy(), None, reasons=("no actor track",))
        turn = acquisition.step(int(frame * 1e9 / RATE_HZ), hold, world_from_drone=world_from_drone,
                                world_from_camera=world_from_camera, dt_s=1 / RATE_HZ)  # fmt: skip
        notices += turn.notices
        if turn.setpoint is None:
            break
        positions.append(turn.setpoint.position_m)
        assert safety.vehicle_limits().contains(turn.result.setpoint_m), "every camera setpoint sent stays inside the fence"
        yaw = heading(turn.setpoint)
    assert turn.setpoint is None and "geofence or altitude limit" in notices[-1] and "stopped" in notices[-1]
    assert all(np.array_equal(position, drone_m) for position in positions)
    camera_x = drone_m[0] + math.cos(yaw) * CAMERA_OFFSET_M[0]
    assert safety.geofence_m - 1 / RATE_HZ * CAMERA_OFFSET_M[0] < camera_x <= safety.geofence_m, "it turned until the fence, no further"


def test_over_mavlink_the_search_streams_one_position_and_a_turning_heading(tmp_path):
    """The emulated vehicle, faced away: until the actor is found every position target is the same, and the yaw turns within the rate."""
    from test_mavlink import behind_the_actor, free_port

    from ppacap.backends.mavlink import ned
    from ppacap.backends.mavlink.emulator import Autopilot, VehicleEmulator
    from ppacap.live.config import MavlinkConfig

    port = free_port()
    acquire = AcquireParams(mode=Acquire.YAW_SEARCH, yaw_rate_radps=1.0)
    params = FlightParams(
        camera_preset=CameraPreset.D435_424, drone=MavlinkConfig(connect=f"udpin:127.0.0.1:{port}"),
        camera=SimCameraConfig(duration_s=6.0, mesh_rate_hz=0.0), acquire=acquire,
    )  # fmt: skip
    camera, start_ned, yaw_ned = behind_the_actor(params)
    with VehicleEmulator(port, autopilot=Autopilot.ARDUPILOT, position_ned_m=start_ned, yaw_ned_rad=yaw_ned + math.pi) as vehicle:
        run_flight(params, tmp_path / "flight.mcap", camera=camera)
    targets, yaws = np.array(vehicle.targets_ned_m), np.array(vehicle.target_yaws_ned_rad)
    searched = int(np.argmax(np.any(targets != targets[0], axis=1)))  # the first target of the loop flying
    assert searched > 20 and np.allclose(targets[0], start_ned, atol=1e-3)
    world_yaws = np.array([ned.world_yaw_from_ned(yaw) for yaw in yaws[:searched]])
    turns = np.array([wrap_angle(b - a) for a, b in itertools.pairwise(world_yaws)])
    assert np.all(turns >= -1e-6) and np.all(turns <= acquire.yaw_rate_radps / RATE_HZ + 1e-6), "counter-clockwise within the rate"
    assert wrap_angle(world_yaws[-1] - world_yaws[0]) > 1.5, "it turned towards the actor until it was found"
    frames, _ = read(tmp_path / "flight.mcap")
    assert any(step.action == "fly" for _, step, _, _ in frames), "and the loop took over"


def test_the_search_never_leads_a_vehicle_that_does_not_follow_by_more_than_one_frame():
    """Before OFFBOARD / GUIDED the vehicle streams but keeps its heading: the commanded heading waits for it."""
    acquire = AcquireParams(mode=Acquire.YAW_SEARCH, yaw_rate_radps=1.0)
    acquisition = Acquisition(acquire, safety=SafetyParams())
    world_from_drone = make_transform(matrix_from_quat(quat_from_yaw(0.3)), [0.0, 0.0, 2.0])
    world_from_camera = world_from_drone @ drone_from_camera(0.2)
    hold = StepResult(Action.HOLD, world_from_camera[:3, 3].copy(), None, reasons=("no actor track",))
    headings = []
    for frame in range(30):
        turn = acquisition.step(int(frame * 1e9 / RATE_HZ), hold, world_from_drone=world_from_drone,
                                world_from_camera=world_from_camera, dt_s=1 / RATE_HZ)  # fmt: skip
        headings.append(heading(turn.setpoint))
    assert np.allclose(headings, 0.3 + acquire.yaw_rate_radps / RATE_HZ)


def test_the_search_is_the_live_loops_option(tmp_path):
    from test_cli import assert_clean_error, run

    out = str(tmp_path / "x.mcap")
    assert_clean_error(run("fly", "--planner", "follow", "--acquire", "yaw-search", "-o", out), "--planner follow flies without it")
    assert_clean_error(run("fly", "--acquire", "spin", "-o", out), "spin")


def test_a_lost_track_starts_a_search_that_keeps_out_of_the_lost_actors_radius_and_a_new_track_ends_it():
    """The actor lost at the origin, the drone 3 m from it facing +y: turning towards the actor
    would bring the camera inside R_safe (3.5 m from the actor's ground point), so the search stops there."""
    from ppacap.messages.ppacap import ActorTrack, TrackStatus
    from ppacap.perception.track import STATE_NAMES
    from ppacap.pipeline.stage import Envelope

    def track(status: TrackStatus, stamp_ns: int) -> list[Envelope]:
        message = ActorTrack(stamp_ns=stamp_ns, state_names=STATE_NAMES, state=[0.0] * 6, covariance=[0.0] * 36, status=status)
        return [Envelope.of(topics.ACTOR_TRACK, message)]

    safety = SafetyParams(safe_radius_m=3.5)
    acquisition = Acquisition(AcquireParams(mode=Acquire.YAW_SEARCH, yaw_rate_radps=1.0), safety=safety)
    drone_m, yaw = np.array([3.0, 0.0, 2.0]), math.pi / 2
    notices, cameras = [], []
    for frame in range(60):
        stamp_ns = int(frame * 1e9 / RATE_HZ)
        world_from_drone = make_transform(matrix_from_quat(quat_from_yaw(yaw)), drone_m)
        world_from_camera = world_from_drone @ drone_from_camera(0.0)
        hold = StepResult(Action.HOLD, world_from_camera[:3, 3].copy(), None, ("track lost",), outputs=track(TrackStatus.LOST, stamp_ns))
        turn = acquisition.step(stamp_ns, hold, world_from_drone=world_from_drone, world_from_camera=world_from_camera, dt_s=1 / RATE_HZ)
        notices += turn.notices
        if turn.setpoint is None:
            break
        cameras.append(turn.result.setpoint_m)
        yaw = heading(turn.setpoint)
    assert notices[0] == "actor not in view: yaw search, 15 s left" and "safety radius" in notices[-1], notices
    assert len(cameras) > 10 and all(np.linalg.norm(camera) >= safety.safe_radius_m for camera in cameras)
    found = acquisition.step(
        stamp_ns, dataclasses.replace(hold, action=Action.FLY, outputs=track(TrackStatus.TRACKING, stamp_ns)),
        world_from_drone=world_from_drone, world_from_camera=world_from_camera, dt_s=1 / RATE_HZ,
    )  # fmt: skip
    assert found.setpoint is None and found.notices == [f"actor in view after {stamp_ns / 1e9:.1f} s: the loop takes over"]


def test_the_search_waits_while_the_hold_moves_the_vehicle_out_of_r_safe():
    """A hold inside R_safe is a move out of it: the search (which never translates) lets the loop's hold through until it is done."""
    acquisition = Acquisition(AcquireParams(mode=Acquire.YAW_SEARCH), safety=SafetyParams())
    world_from_drone = make_transform(np.eye(3), [2.0, 0.0, 2.0])
    world_from_camera = world_from_drone @ drone_from_camera(0.0)
    moving_out = StepResult(Action.HOLD, world_from_camera[:3, 3] + [1.0, 0.0, 0.0], None, reasons=("track lost",))
    turn = acquisition.step(0, moving_out, world_from_drone=world_from_drone, world_from_camera=world_from_camera, dt_s=1 / RATE_HZ)
    assert turn.setpoint is None and turn.result is moving_out
    held = dataclasses.replace(moving_out, setpoint_m=world_from_camera[:3, 3].copy())
    turn = acquisition.step(1, held, world_from_drone=world_from_drone, world_from_camera=world_from_camera, dt_s=1 / RATE_HZ)
    assert turn.setpoint is not None and np.allclose(turn.setpoint.position_m, world_from_drone[:3, 3], atol=1e-12)
