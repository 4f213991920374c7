"""Every planner keeps the constraints, holds with a reason on bad input, and the cuboid ranks
views like the true mesh."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import spearmanr

from ppacap.geometry.camera import CameraPreset, CameraSpec
from ppacap.geometry.pointcloud import backproject_grid
from ppacap.geometry.transforms import camera_pose
from ppacap.messages.ppacap import Constraint, PlanStatus
from ppacap.planning.coverage import CoverageMemory, CoverageParams
from ppacap.planning.models import ActorPose, Patches, cuboid_patches, mesh_patches, observed_patches
from ppacap.planning.planners import PLANNERS, SHARED_PARAMS, ActorModel, Planner, PlanParams, TruthMesh, plan_view
from ppacap.planning.ppa import Objective, ppa_values
from ppacap.sim.gait import standing_pose
from ppacap.sim.render import render

SMALL_CAMERA = CameraSpec(48, 36, math.radians(70.0), 15.0)


def box_mesh(pose: ActorPose) -> tuple[np.ndarray, np.ndarray]:
    """A closed box (8 vertices, 12 CCW-outward triangles) the size of the planning cuboid."""
    faces = cuboid_patches(pose)
    depth = np.linalg.norm(faces.centres_m[0] - faces.centres_m[1])
    width = np.linalg.norm(faces.centres_m[2] - faces.centres_m[3])
    corners = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (0.0, 1.0)])
    corners = corners * [depth, width, pose.height_m]
    c, s = math.cos(pose.yaw_rad), math.sin(pose.yaw_rad)
    vertices = corners @ np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]).T + pose.ground_m
    triangles = np.array(
        [[0, 2, 1], [1, 2, 3], [4, 5, 6], [5, 7, 6], [0, 1, 4], [1, 5, 4],
         [2, 6, 3], [3, 6, 7], [0, 4, 2], [2, 4, 6], [1, 3, 5], [3, 7, 5]]
    )[:, ::-1]  # fmt: skip
    return vertices, np.ascontiguousarray(triangles)


def _model(pose: ActorPose) -> ActorModel:
    """Every actor model a planner may need: the box as observed patches and truth, and a memory that saw some of it (seeded)."""
    vertices, triangles = box_mesh(pose)
    memory = CoverageMemory(CoverageParams(), height_m=pose.height_m, reference_m=4.0)
    memory.observed_s[:] = np.random.default_rng(0).uniform(0.0, 6.0, len(memory.observed_s))
    return ActorModel(
        pose, observed=mesh_patches(vertices, triangles), truth=TruthMesh(vertices, triangles), lacking=memory.weighted_patches(pose)
    )


def test_box_mesh_is_outward():
    pose = ActorPose(1.0, 2.0, 0.4, height_m=1.7)
    patches = mesh_patches(*box_mesh(pose))
    outward = np.einsum("ij,ij->i", patches.normals, patches.centres_m - pose.look_at_m)
    assert np.all(outward > 0)


@settings(max_examples=150, deadline=None)
@given(
    planner=st.sampled_from(list(Planner)),
    objective=st.sampled_from(list(Objective)),
    actor_xy=st.tuples(st.floats(-5, 5), st.floats(-5, 5)),
    yaw=st.floats(-math.pi, math.pi),
    azimuth=st.floats(-math.pi, math.pi),
    elevation=st.floats(-0.3, 1.5),
    distance=st.floats(0.0, 14.0),
    radius=st.floats(1.0, 8.0),
    step=st.floats(0.1, 2.0),
    floor=st.floats(0.0, 3.0),
)
def test_no_planner_breaks_a_constraint(planner, objective, actor_xy, yaw, azimuth, elevation, distance, radius, step, floor):
    pose = ActorPose(actor_xy[0], actor_xy[1], yaw, height_m=1.7)
    offset = distance * np.array([math.cos(elevation) * math.cos(azimuth), math.cos(elevation) * math.sin(azimuth), math.sin(elevation)])
    start = pose.ground_m + offset
    params = PlanParams(
        planner=planner, objective=objective, safe_radius_m=radius, max_step_m=step, min_altitude_m=floor,
        enum_directions=8, enum_shells=1, cd_samples=500,
    )  # fmt: skip
    result = plan_view(start, _model(pose), params, camera=SMALL_CAMERA)
    q = result.position_m
    assert np.all(np.isfinite(q)) and np.all(np.isfinite(result.world_from_camera))
    assert np.linalg.norm(q - start) <= step * (1 + 1e-9) + 1e-12
    d_start, d_end = np.linalg.norm(start - pose.ground_m), np.linalg.norm(q - pose.ground_m)
    feasible = d_start >= radius * (1 - 1e-9) and start[2] >= floor - 1e-9  # the planners' tolerance
    if result.status is PlanStatus.HOLD:
        assert result.reason and np.array_equal(q, start)
    elif feasible:
        assert d_end >= radius * (1 - 1e-9)
        assert q[2] >= floor - 1e-9
    else:
        assert d_end >= d_start - 1e-9, "moved inward from inside the safety radius"
        assert q[2] >= min(start[2], floor) - 1e-9
        assert planner is Planner.NONE or result.status is PlanStatus.RECOVERY


@pytest.mark.parametrize("planner", list(Planner))
def test_degenerate_input_holds_with_a_reason(planner):
    pose = ActorPose(0.0, 0.0, 0.0, height_m=1.7)
    params = PlanParams(planner=planner, enum_directions=8, enum_shells=1, cd_samples=500)
    cases = [
        (np.array([np.nan, 0.0, 2.0]), _model(pose)),
        (np.array([6.0, 0.0, 2.0]), ActorModel(ActorPose(0.0, np.inf, 0.0), observed=_model(pose).observed)),
        (pose.look_at_m, _model(pose)),
    ]
    for start, model in cases:
        result = plan_view(start, model, params, camera=SMALL_CAMERA)
        assert result.status is PlanStatus.HOLD and result.reason
        assert np.all(np.isfinite(result.position_m))
    if planner in (Planner.PPA_MESH, Planner.PPA_OBSERVED, Planner.PPA_COMPLETE):
        for patches in (None, Patches.empty(), Patches(np.full((3, 3), np.nan), np.ones((3, 3)), np.ones(3))):
            model = ActorModel(pose, observed=patches, lacking=patches)
            result = plan_view(np.array([6.0, 0.0, 2.0]), model, params)
            assert result.status is PlanStatus.HOLD and "patches" in result.reason
    if planner in (Planner.ENUM_COVERAGE, Planner.ENUM_CD):
        result = plan_view(np.array([6.0, 0.0, 2.0]), ActorModel(pose), params)
        assert result.status is PlanStatus.HOLD and "ground-truth" in result.reason


def test_greedy_moves_along_the_viewing_ray_to_the_sphere():
    pose = ActorPose(1.0, -2.0, 0.0)
    start = pose.ground_m + np.array([6.0, 3.0, 2.0])
    params = PlanParams(planner=Planner.GREEDY, safe_radius_m=6.0, max_step_m=1.0, min_altitude_m=0.5)
    result = plan_view(start, ActorModel(pose), params)
    ray = (start - pose.ground_m) / np.linalg.norm(start - pose.ground_m)
    assert np.linalg.norm(result.position_m - pose.ground_m) == pytest.approx(6.0)
    np.testing.assert_allclose(np.cross(result.position_m - pose.ground_m, ray), 0.0, atol=1e-12)
    assert Constraint.SAFETY in result.active
    far = plan_view(pose.ground_m + np.array([12.0, 0.0, 3.0]), ActorModel(pose), params)
    assert np.linalg.norm(far.position_m - (pose.ground_m + [12.0, 0.0, 3.0])) == pytest.approx(1.0)


def test_enumeration_picks_the_best_candidate_and_ppa_improves():
    pose = ActorPose(0.0, 0.0, 0.0, height_m=1.7)
    start = np.array([0.0, -6.0, 2.0])  # looking at the actor's left side
    model = _model(pose)
    for planner in (Planner.ENUM_COVERAGE, Planner.ENUM_CD):
        result = plan_view(start, model, PlanParams(planner=planner, enum_directions=16, cd_samples=2000), camera=SMALL_CAMERA)
        assert result.status is PlanStatus.PLANNED and result.iterations > 1
        assert result.value_after >= result.value_before
    result = plan_view(start, model, PlanParams(planner=Planner.PPA_CUBOID, objective=Objective.FRONT_COS))
    assert result.value_after > result.value_before and result.iterations >= 2


def test_ppa_mesh_plans_on_an_observed_view(body):
    pose = ActorPose(0.0, 0.0, 0.0, height_m=body.height_m)
    vertices, _ = body.pose(standing_pose().rotvecs[None])
    spec = CameraPreset.D435_424.spec()
    start = np.array([4.0, 2.0, 2.0])
    view = render(spec, camera_pose(start, pose.look_at_m), vertices[0], body.triangles, body.vertex_colors)
    observed = observed_patches(view.depth_m, view.mask, spec.intrinsics, camera_pose(start, pose.look_at_m))
    assert len(observed) > 500
    facing = np.einsum("ij,ij->i", observed.normals, start - observed.centres_m)
    assert np.all(facing >= 0)
    result = plan_view(start, ActorModel(pose, observed=observed), PlanParams(planner=Planner.PPA_MESH), camera=spec)
    assert result.status is PlanStatus.PLANNED and result.value_after > result.value_before


def reference_observed_patches(depth_m, mask, intrinsics, world_from_camera, *, stride, max_edge_m=0.05) -> Patches:
    """The original triangulation over every block of the whole image: the reference the fast one must reproduce."""
    points, valid = backproject_grid(depth_m[::stride, ::stride], intrinsics, world_from_camera, stride=stride)
    valid &= mask[::stride, ::stride]
    h, w = valid.shape
    index = np.arange(h * w).reshape(h, w)
    tl, tr, bl, br = (c.ravel() for c in (index[:-1, :-1], index[:-1, 1:], index[1:, :-1], index[1:, 1:]))
    triangles = np.concatenate([np.stack([tl, bl, tr], 1), np.stack([tr, bl, br], 1)])
    triangles = triangles[valid.ravel()[triangles].all(axis=1)]
    flat = points.reshape(-1, 3)
    a, b, c = (flat[triangles[:, i]] for i in range(3))
    limit = max_edge_m * stride
    short = (np.linalg.norm(b - a, axis=1) <= limit) & (np.linalg.norm(c - b, axis=1) <= limit) & (np.linalg.norm(a - c, axis=1) <= limit)
    patches = mesh_patches(flat, triangles[short])
    facing = np.einsum("ij,ij->i", patches.normals, world_from_camera[:3, 3] - patches.centres_m) >= 0
    return Patches(patches.centres_m, np.where(facing[:, None], patches.normals, -patches.normals), patches.areas_m2)


@pytest.mark.parametrize("stride", [1, 2, 3])
def test_observed_patches_equal_the_whole_image_triangulation(body, stride):
    """Cropping to the mask and sharing edges changes nothing: same triangles in the same order, same geometry."""
    pose = ActorPose(0.3, -0.2, 0.0, height_m=body.height_m)
    vertices, _ = body.pose(standing_pose().rotvecs[None])
    spec = CameraPreset.D435.spec()
    rng = np.random.default_rng(3)
    for start in (np.array([4.5, 1.0, 2.0]), np.array([-2.5, 2.0, 1.2])):
        world_from_camera = camera_pose(start, pose.look_at_m)
        view = render(spec, world_from_camera, vertices[0], body.triangles, body.vertex_colors)
        noisy = np.where(view.depth_m > 0, view.depth_m + rng.normal(scale=0.02, size=view.depth_m.shape), 0.0)  # edges over the limit
        for depth in (view.depth_m, noisy):
            fast = observed_patches(depth, view.mask, spec.intrinsics, world_from_camera, stride=stride)
            reference = reference_observed_patches(depth, view.mask, spec.intrinsics, world_from_camera, stride=stride)
            assert len(fast) == len(reference) > 100
            np.testing.assert_allclose(fast.centres_m, reference.centres_m, rtol=0, atol=1e-12)
            np.testing.assert_allclose(fast.normals, reference.normals, rtol=0, atol=1e-12)
            np.testing.assert_allclose(fast.areas_m2, reference.areas_m2, rtol=1e-12, atol=0)
    empty = observed_patches(view.depth_m, np.zeros_like(view.mask), spec.intrinsics, world_from_camera, stride=stride)
    assert len(empty) == 0


@pytest.mark.parametrize("objective", list(Objective))
def test_cuboid_ranks_views_like_the_true_mesh(body, objective):
    """The paper's Sec. VI-A claim on a standing actor: Spearman of cuboid vs mesh PPA > 0.8."""
    vertices, _ = body.pose(standing_pose().rotvecs[None])
    pose = ActorPose(0.0, 0.0, 0.0, height_m=body.height_m)
    mesh = mesh_patches(vertices[0], body.triangles)
    rng = np.random.default_rng(0)
    n = 200
    r, azimuth, elevation = rng.uniform(3, 10, n), rng.uniform(-np.pi, np.pi, n), rng.uniform(0.1, 1.2, n)
    views = np.stack([r * np.cos(elevation) * np.cos(azimuth), r * np.cos(elevation) * np.sin(azimuth), r * np.sin(elevation)], 1)
    on_mesh = ppa_values(views, mesh, look_at_m=pose.look_at_m, objective=objective)
    on_cuboid = ppa_values(views, cuboid_patches(pose), look_at_m=pose.look_at_m, objective=objective)
    assert spearmanr(on_mesh, on_cuboid).statistic > 0.8


def test_every_planner_is_registered_and_every_parameter_has_a_reader():
    assert set(PLANNERS) == set(Planner)
    declared = {name for spec in PLANNERS.values() for name in spec.params}
    assert declared <= set(PlanParams.model_fields), "a planner declares a parameter PlanParams lacks"
    assert set(PlanParams.model_fields) == declared | set(SHARED_PARAMS), "a PlanParams field no planner reads"


def test_ppacap_fly_offers_exactly_the_live_planners():
    from ppacap.live.config import FlyPlanner

    live = {planner.value for planner, spec in PLANNERS.items() if spec.live}
    assert {choice.value for choice in FlyPlanner} == live | {"follow"}
