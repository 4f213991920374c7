"""The live loop on the simulator: perception -> planning -> safety drives the drone."""

from __future__ import annotations

import numpy as np
import pytest

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.geometry.camera import CameraPreset
from ppacap.geometry.transforms import transform_from_pose
from ppacap.live.config import FlightParams, FlyPlanner, LivePlanParams, SimCameraConfig
from ppacap.live.flight import run_flight
from ppacap.live.safety import SafetyParams
from ppacap.sim.path import Scenario


@pytest.fixture(scope="module", params=["line", "circle", "waypoints"])
def live_flight(request, tmp_path_factory, body):
    """25 s walks: the circle (radius 4 m at 1 m/s) closes once; the waypoints walk turns three times."""
    params = FlightParams(
        camera=SimCameraConfig(duration_s=25.0, scenario=request.param, mesh_rate_hz=0.0), camera_preset=CameraPreset.D435_424,
        plan=LivePlanParams(planner=FlyPlanner.PPA_CUBOID), safety=SafetyParams(safe_radius_m=3.5), seed=2,
    )  # fmt: skip
    path = tmp_path_factory.mktemp("live") / "flight.mcap"
    return params, run_flight(params, path), path


def test_the_loop_keeps_the_actor_in_view_and_outside_the_safety_radius(live_flight):
    params, summary, path = live_flight
    # On the waypoints walk the actor, turning at a waypoint, walks beneath the hovering drone
    # (0.1 m apart on the ground, the camera 3.9 m up: outside R_safe, but out of the view below
    # it) for about a second: the sphere of R_safe does not keep a horizontal stand-off.
    assert summary.actor_in_view >= (0.9 if params.camera.scenario is Scenario.WAYPOINTS else 0.95)
    by_time: dict[int, dict] = {}
    for raw in ArtifactReader(path).messages([topics.DRONE_STATE, topics.ACTOR_TRUTH, topics.LOOP_STEP, topics.VIEW_PLAN, topics.TF]):
        by_time.setdefault(raw.log_time_ns, {})[raw.topic] = raw.decode()
    distances, flying = [], 0
    for messages in by_time.values():
        tf = {(t.parent_frame_id, t.child_frame_id): t for t in messages[topics.TF].transforms}
        world_from_drone = transform_from_pose(messages[topics.DRONE_STATE].pose)
        actor = transform_from_pose(messages[topics.ACTOR_TRUTH].world_from_actor)[:3, 3]
        camera = (
            world_from_drone[:3, :3]
            @ np.array([tf["drone", "camera"].translation.x, tf["drone", "camera"].translation.y, tf["drone", "camera"].translation.z])
            + world_from_drone[:3, 3]
        )
        distances.append(np.linalg.norm(camera - np.array([actor[0], actor[1], 0.0])))
        flying += messages[topics.LOOP_STEP].action == "fly"
    assert min(distances) >= params.safety.safe_radius_m, "R_safe is never violated (against the true actor)"
    assert summary.min_range_m == pytest.approx(min(distances), abs=0.05), "the summary's closest approach is the one R_safe bounds"
    assert summary.min_distance_m < summary.min_range_m, "the horizontal one is shorter: the camera flies above the actor"
    assert flying >= 0.95 * len(by_time)
    assert len(by_time) == summary.frames


def test_the_planned_views_are_flown(live_flight):
    _params, summary, path = live_flight
    plans = {r.log_time_ns: r.decode() for r in ArtifactReader(path).messages([topics.VIEW_PLAN])}
    states = {r.log_time_ns: r.decode() for r in ArtifactReader(path).messages([topics.DRONE_STATE])}
    stamps = sorted(plans)
    assert len(stamps) >= 0.95 * summary.frames and all(p.planner == "ppa-cuboid" for p in plans.values())
    # A second after each plan, the drone has gone where that plan pointed (within the 1 m step).
    ahead = [
        np.linalg.norm(transform_from_pose(states[b].pose)[:3, 3] - transform_from_pose(plans[a].target_pose)[:3, 3])
        for a, b in zip(stamps, stamps[15:], strict=False)
    ]
    assert np.median(ahead) < 1.0
    gained = [p.ppa_after - p.ppa_before for p in plans.values()]
    assert np.mean(gained) > 0


def test_latency_is_recorded_and_reported(live_flight):
    _, summary, path = live_flight
    steps = [r.decode() for r in ArtifactReader(path).messages([topics.LOOP_STEP])]
    assert len(steps) == summary.frames and all(s.latency_ms > 0 for s in steps)
    assert summary.latency_p99_ms >= summary.latency_p50_ms > 0
    logs = [r.decode().message for r in ArtifactReader(path).messages([topics.LOG])]
    assert any("p99" in line for line in logs)


def test_a_camera_that_stops_delivering_makes_the_loop_hold(tmp_path, body):
    """No frame for --frame-timeout-s: the failsafe holds the drone and the turn is recorded."""
    import time as clock

    from ppacap.sim.world import SimCamera

    class Stalling(SimCamera):
        def wait(self, timeout_s):
            if 10 <= self.index < 13 and not getattr(self, "_stalled", False):
                self._stalled = True
                clock.sleep(timeout_s)
                return None
            self._stalled = False
            return super().wait(timeout_s)

    params = FlightParams(
        camera=SimCameraConfig(duration_s=2.0, mesh_rate_hz=0.0),
        camera_preset=CameraPreset.D435_424,
        safety=SafetyParams(frame_timeout_s=0.05),
    )
    sim = params.camera
    camera = Stalling(params.camera_preset.spec(), scenario=sim.scenario, duration_s=sim.duration_s, speed_mps=sim.speed_mps,
                      shape=sim.body.shape(), detail=sim.body.detail(seed=params.seed), seed=params.seed, mesh_rate_hz=0.0)  # fmt: skip
    summary = run_flight(params, tmp_path / "stalled.mcap", camera=camera)
    assert summary.frames == camera.frame_count
    steps = [raw.decode() for raw in ArtifactReader(tmp_path / "stalled.mcap").messages([topics.LOOP_STEP])]
    holds = [step for step in steps if step.reasons == ["no camera frame"]]
    assert len(holds) == 3 and all(step.action == "hold" for step in holds)
    assert len(steps) == summary.frames + 3 and steps[-1].action == "fly"
