"""ppa-complete (issue 20): the memory of what each patch of the actor has been seen, and the planner that flies to what it lacks."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.geometry.camera import CameraPreset
from ppacap.geometry.transforms import camera_pose, transform_from_pose
from ppacap.live.config import FlightParams, FlyPlanner, LivePlanParams, SimCameraConfig
from ppacap.live.flight import run_flight
from ppacap.messages.ppacap import CoverageState, PlanStatus
from ppacap.pipeline.stage import Envelope
from ppacap.planning.coverage import MAX_FRAME_GAP_S, CoverageLayout, CoverageMemory, CoverageParams, view_worth
from ppacap.planning.models import ActorPose, Patches
from ppacap.planning.planners import ActorModel, Planner, PlanParams, plan_view
from ppacap.planning.ppa import Objective, local_vp_step, ppa_value_and_gradient
from ppacap.sim.path import Scenario
from ppacap.stages.plan import PLAN

SPEC = CameraPreset.D435.spec()
K = SPEC.intrinsics
WHOLE_IMAGE = (0.0, 0.0, float(SPEC.width_px), float(SPEC.height_px))
POSE = ActorPose(1.0, -2.0, 0.3, height_m=1.7)


def _camera(pose: ActorPose, azimuth_rad: float, *, range_m: float = 4.0, height_m: float = 2.0) -> np.ndarray:
    """world_from_camera at ``azimuth_rad`` from the actor's heading, aimed at its centre."""
    heading = pose.yaw_rad + azimuth_rad
    position = pose.ground_m + np.array([range_m * math.cos(heading), range_m * math.sin(heading), height_m])
    return camera_pose(position, pose.look_at_m)


def _sector(layout: CoverageLayout, k: int) -> slice:
    return slice(k * layout.bands, (k + 1) * layout.bands)


def test_the_layout_is_an_outward_elliptic_cylinder_with_its_top():
    layout = CoverageLayout.of(height_m=1.7, sectors=16, bands=3)
    p = layout.patches
    assert len(p) == 16 * 3 + 1
    np.testing.assert_allclose(np.linalg.norm(p.normals, axis=1), 1.0)
    axis = p.centres_m - np.array([0.0, 0.0, 1.0]) * p.centres_m[:, 2:3]
    assert np.all(np.einsum("ij,ij->i", p.normals[:-1], axis[:-1]) > 0), "side normals point away from the axis"
    np.testing.assert_allclose(p.normals[_sector(layout, 0)], [[1.0, 0.0, 0.0]] * 3, atol=1e-12)  # sector 0 faces the heading
    a, b = 0.19 * 1.7 / 2, 0.28 * 1.7 / 2
    perimeter = math.pi * (3 * (a + b) - math.sqrt((3 * a + b) * (a + 3 * b)))  # Ramanujan
    assert p.areas_m2[:-1].sum() == pytest.approx(perimeter * 1.7, rel=0.01)
    assert p.areas_m2[-1] == pytest.approx(math.pi * a * b)


def test_a_view_is_worth_its_pixel_density_over_the_reference_views():
    layout = CoverageLayout.of(height_m=1.7, sectors=16, bands=3)
    patches = layout.in_world(POSE)
    camera = _camera(POSE, 0.0)
    worth = view_worth(patches, camera, K, WHOLE_IMAGE, reference_m=4.0)
    rays = camera[:3, 3] - patches.centres_m
    distance = np.linalg.norm(rays, axis=1)
    cosine = np.einsum("ij,ij->i", rays, patches.normals) / distance
    expected = np.where(cosine > 0, cosine * (4.0 / distance) ** 2, 0.0)
    np.testing.assert_allclose(worth, expected, rtol=1e-12)
    assert worth[_sector(layout, 0)].min() > 0.7 and worth[_sector(layout, 8)].max() == 0.0  # front seen, back not
    beside = view_worth(patches, camera, K, (0.0, 0.0, 5.0, 5.0), reference_m=4.0)
    assert beside.max() == 0.0, "a box elsewhere in the image: the actor's patches were not seen"


def test_the_memory_counts_time_not_frames_and_caps_gaps():
    def observed(rate_hz: float, seconds: float, gap_s: float = 0.0) -> np.ndarray:
        memory = CoverageMemory(CoverageParams(), height_m=1.7, reference_m=4.0)
        stamps = np.arange(round(rate_hz * seconds)) / rate_hz
        stamps[len(stamps) // 2 :] += gap_s
        for stamp in stamps:
            memory.observe(int(stamp * 1e9), POSE, _camera(POSE, 0.0), K, WHOLE_IMAGE)
        return memory.observed_s

    at_15, at_30 = observed(15.0, 2.0), observed(30.0, 2.0)
    front = at_15.argmax()
    assert at_15[front] > 0
    # the first frame has no interval: N frames count N - 1 intervals
    np.testing.assert_allclose(at_15 / (29 / 15), at_30 / (59 / 30), rtol=1e-9)
    gapped = observed(15.0, 2.0, gap_s=5.0)
    np.testing.assert_allclose(gapped / (28 / 15 + MAX_FRAME_GAP_S), at_15 / (29 / 15), rtol=1e-9)


def test_nothing_is_seen_without_a_detection_and_lack_only_falls():
    memory = CoverageMemory(CoverageParams(saturation_s=1.0), height_m=1.7, reference_m=4.0)
    lacks = [memory.lack.copy()]
    for index in range(40):
        box = None if index % 3 == 0 else WHOLE_IMAGE
        memory.observe(index * 66_666_667, POSE, _camera(POSE, 0.1 * index), K, box)
        lacks.append(memory.lack.copy())
    lacks_array = np.array(lacks)
    assert np.all(np.diff(lacks_array, axis=0) <= 0) and np.all(lacks_array > 0) and np.all(lacks_array <= 1)
    blind = CoverageMemory(CoverageParams(), height_m=1.7, reference_m=4.0)
    for index in range(10):
        blind.observe(index * 66_666_667, POSE, _camera(POSE, 0.0), K, None)
    assert blind.observed_s.max() == 0.0


@settings(max_examples=60, deadline=None)
@given(
    observed=st.lists(st.floats(0.0, 10.0), min_size=49, max_size=49),
    azimuth=st.floats(-math.pi, math.pi),
    range_m=st.floats(4.0, 9.0),
    height_m=st.floats(1.0, 5.0),
    objective=st.sampled_from(list(Objective)),
)
def test_the_lack_weighted_objective_has_the_exact_gradient(observed, azimuth, range_m, height_m, objective):
    memory = CoverageMemory(CoverageParams(completeness=0.9), height_m=1.7, reference_m=4.0)
    memory.observed_s[:] = observed
    patches = memory.weighted_patches(POSE)
    p = _camera(POSE, azimuth, range_m=range_m, height_m=height_m)[:3, 3]
    axis = (POSE.look_at_m - p) / np.linalg.norm(POSE.look_at_m - p)
    rays = (p - patches.centres_m) / np.linalg.norm(p - patches.centres_m, axis=1, keepdims=True)
    assume(np.abs(patches.normals @ axis).min() > 1e-3 and np.abs(np.einsum("ij,ij->i", rays, patches.normals)).min() > 1e-3)  # no kink
    _, gradient = ppa_value_and_gradient(p, patches, look_at_m=POSE.look_at_m, objective=objective)
    h = 1e-6
    numeric = [
        (
            ppa_value_and_gradient(p + h * axis, patches, look_at_m=POSE.look_at_m, objective=objective)[0]
            - ppa_value_and_gradient(p - h * axis, patches, look_at_m=POSE.look_at_m, objective=objective)[0]
        )
        / (2 * h)
        for axis in np.eye(3)
    ]
    np.testing.assert_allclose(gradient, numeric, rtol=1e-5, atol=1e-7 * np.abs(gradient).max())


def _params(**coverage) -> PlanParams:
    return PlanParams(planner=Planner.PPA_COMPLETE, safe_radius_m=4.0, max_step_m=1.0, coverage=CoverageParams(**coverage))


def _behind_with_the_back_seen(params: PlanParams) -> tuple[np.ndarray, ActorModel]:
    memory = CoverageMemory(params.coverage, height_m=1.7, reference_m=4.0)
    layout = memory.layout
    for k in range(5, 12):  # the back half, long and well
        memory.observed_s[_sector(layout, k)] = 20.0
    start = _camera(POSE, math.pi, range_m=3.6, height_m=1.8)[:3, 3]
    return start, ActorModel(POSE, lacking=memory.weighted_patches(POSE))


def _azimuth(q: np.ndarray) -> float:
    return (math.atan2(q[1] - POSE.y_m, q[0] - POSE.x_m) - POSE.yaw_rad) % (2 * math.pi)


def test_behind_a_seen_back_it_heads_around_the_actor_within_t_and_the_sphere():
    params = _params()
    start, model = _behind_with_the_back_seen(params)
    result = plan_view(start, model, params)
    assert result.status is PlanStatus.PLANNED and result.reason.startswith("heading")
    q = result.position_m
    assert np.linalg.norm(q - start) <= 1.0 + 1e-9
    assert 4.0 * (1 - 1e-9) <= np.linalg.norm(q - POSE.ground_m) <= np.linalg.norm(start - POSE.ground_m), "towards the sphere, never in"
    assert abs(_azimuth(q) - math.pi) > 0.2, "it moved around the actor, not along the ray"
    assert result.value_after > result.value_before


def test_without_completeness_it_is_local_vp_on_its_patches():
    """Weight 0: the paper's PPA on the memory's patches, whatever was seen (the goal is where the camera is)."""
    params = _params(completeness=0.0)
    start, model = _behind_with_the_back_seen(params)
    result = plan_view(start, model, params)
    step = local_vp_step(
        start, model.lacking, look_at_m=POSE.look_at_m, anchor_m=POSE.ground_m, safe_radius_m=4.0, min_altitude_m=1.0,
        max_step_m=1.0, min_sub_step_m=params.sub_step_m, objective=params.objective, focal_px=SPEC.focal_px,
    )  # fmt: skip
    np.testing.assert_array_equal(result.position_m, step.position_m)


def _elevation_deg(q: np.ndarray) -> float:
    e = q - POSE.ground_m
    return math.degrees(math.atan2(e[2], math.hypot(e[0], e[1])))


def test_with_only_the_top_lacking_it_never_climbs_over_the_actor():
    """A standing actor seen all round: the exact-gradient step alone climbs over it (where a
    person is too small to detect); ppa-complete stops at MAX_ELEVATION_RAD within every limit."""
    params = _params()
    memory = CoverageMemory(params.coverage, height_m=1.7, reference_m=4.0)
    memory.observed_s[:-1] = 20.0  # every side, long and well; the top never
    model = ActorModel(POSE, lacking=memory.weighted_patches(POSE))
    q = _camera(POSE, 2.0, range_m=3.6, height_m=2.0)[:3, 3]
    free = q.copy()
    for _ in range(20):
        result = plan_view(q, model, params)
        assert result.status is PlanStatus.PLANNED, result.reason
        assert np.linalg.norm(result.position_m - q) <= 1.0 + 1e-9 and result.position_m[2] >= 1.0 - 1e-9
        assert np.linalg.norm(result.position_m - POSE.ground_m) >= 4.0 * (1 - 1e-6)
        q = result.position_m
        free = local_vp_step(
            free, model.lacking, look_at_m=POSE.look_at_m, anchor_m=POSE.ground_m, safe_radius_m=4.0, min_altitude_m=1.0,
            max_step_m=1.0, min_sub_step_m=params.sub_step_m, objective=params.objective, focal_px=SPEC.focal_px,
        ).position_m  # fmt: skip
        assert _elevation_deg(q) <= 45.0 + 1e-6
    assert _elevation_deg(free) > 60.0, "the uncapped step climbs over the actor"
    assert _elevation_deg(q) > 40.0, "it rises to the cap for the top"


def test_a_missing_memory_holds_with_a_reason():
    params = _params()
    start = np.array([6.0, 0.0, 2.0])
    for lacking in (None, Patches.empty(), Patches(np.full((3, 3), np.nan), np.ones((3, 3)), np.ones(3))):
        result = plan_view(start, ActorModel(ActorPose(0.0, 0.0, 0.0), lacking=lacking), params)
        assert result.status is PlanStatus.HOLD and "coverage patches" in result.reason, result.reason


@pytest.fixture(scope="module")
def complete_flight(tmp_path_factory, body):
    """A 4 s circle walk flown by ppa-complete at 424x240."""
    params = FlightParams(
        camera=SimCameraConfig(duration_s=4.0, scenario=Scenario.CIRCLE, mesh_rate_hz=0.0), camera_preset=CameraPreset.D435_424,
        plan=LivePlanParams(planner=FlyPlanner.PPA_COMPLETE), seed=3,
    )  # fmt: skip
    path = tmp_path_factory.mktemp("complete") / "flight.mcap"
    return params, run_flight(params, path), path


def test_ppa_complete_flies_records_its_memory_and_keeps_the_safety_radius(complete_flight):
    params, summary, path = complete_flight
    reader = ArtifactReader(path)
    plans = [r.decode() for r in reader.messages([topics.VIEW_PLAN])]
    states = [r.decode_as(CoverageState) for r in reader.messages([topics.PLAN_COVERAGE])]
    assert len(plans) == len(states) == summary.frames > 50
    assert sum(plan.status is PlanStatus.PLANNED for plan in plans) >= 0.95 * len(plans), {plan.reason for plan in plans}
    observed = np.array([state.observed_s for state in states])
    assert np.all(np.diff(observed, axis=0) >= 0) and observed[-1].max() > 0.5
    assert summary.actor_in_view >= 0.95 and summary.min_range_m >= params.safety.safe_radius_m
    scenes = [r.decode() for r in reader.messages([topics.PLAN_SCENE])]
    assert all(any(entity.id == "actor-coverage" and entity.triangles for entity in scene.entities) for scene in scenes)
    truths = [r.decode() for r in reader.messages([topics.ACTOR_TRUTH])]
    drones = [r.decode() for r in reader.messages([topics.DRONE_STATE])]
    for truth, state in zip(truths, drones, strict=True):
        actor, drone = transform_from_pose(truth.world_from_actor)[:3, 3], transform_from_pose(state.pose)[:3, 3]
        assert np.hypot(*(drone[:2] - actor[:2])) >= params.safety.safe_radius_m


def test_the_offline_plan_stage_rebuilds_the_recorded_memory(complete_flight):
    """The memory is a function of the recording (track, detection, calibration, poses): the plan stage replays it exactly."""
    params, _summary, path = complete_flight
    processor = PLAN.processor(params.plan.stage_params(params.safety, camera_preset=params.camera_preset))
    replayed = []
    for raw in ArtifactReader(path).messages(list(PLAN.input_topics)):
        replayed += processor.process(Envelope.from_raw(raw))
    replayed += processor.finish()
    recorded = [r.decode() for r in ArtifactReader(path).messages([topics.PLAN_COVERAGE, topics.VIEW_PLAN])]
    assert [e.message for e in replayed if e.topic in (topics.PLAN_COVERAGE, topics.VIEW_PLAN)] == recorded


def test_eval_flight_draws_the_memory_and_the_drone_around_the_actor(complete_flight, tmp_path):
    from test_cli import run

    from ppacap.evaluation.plots import png_title
    from ppacap.evaluation.scoring import coverage_history

    _params, summary, path = complete_flight
    history = coverage_history(path)
    assert history is not None and history.lack.shape == (summary.frames, 16)
    assert np.all(np.diff(history.lack, axis=0) <= 0) and np.all(np.abs(history.camera_azimuth_rad) <= math.pi)
    result = run("eval", "flight", str(path), "--every-n", "20", "-o", str(tmp_path / "eval"))
    assert result.returncode == 0, result.stderr
    assert "flight_memory.png" in result.stdout and "ppa-complete's memory" in png_title(tmp_path / "eval" / "flight_memory.png")


def test_a_memory_that_does_not_fit_its_layout_is_refused_by_name(tmp_path):
    from ppacap.artifacts.container import RecordingWriter
    from ppacap.errors import PpacapError
    from ppacap.evaluation.scoring import coverage_history
    from ppacap.messages.foxglove import Pose
    from ppacap.messages.ppacap import ActorTrack, DroneState, TrackStatus

    flight = tmp_path / "flight.mcap"
    names = ["x_m", "y_m", "vx_mps", "vy_mps", "yaw_rad"]
    with RecordingWriter(flight) as writer:
        writer.write(topics.DRONE_STATE, DroneState(stamp_ns=1, pose=Pose()))
        writer.write(topics.ACTOR_TRACK, ActorTrack(stamp_ns=1, state_names=names, state=[4.0, 0, 0, 0, 0], covariance=[0.0] * 25,
                                                    status=TrackStatus.TRACKING))  # fmt: skip
        writer.write(topics.PLAN_COVERAGE, CoverageState(stamp_ns=1, sectors=16, bands=3, observed_s=[0.0] * 5, lack=[1.0] * 5))
    with pytest.raises(PpacapError, match="holds 5 lack values for 16 sectors x 3 bands"):
        coverage_history(flight)
