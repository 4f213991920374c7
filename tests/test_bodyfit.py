"""The body fit: its fast posing equals anny's, it recovers a body anny itself generated, it is
deterministic, and degenerate input gives finite poses or a clear error."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from ppacap.errors import PpacapError
from ppacap.perception.detect import KeypointNoise, truth_keypoints
from ppacap.sim.body import PHENOTYPES, BodyShape, body_model
from ppacap.sim.gait import gait_pose

FAST = {"vertex_spacing_m": 0.06, "max_points": 150, "shape_frames": 4, "shape_iterations": 80, "pose_iterations": 60, "frame_step": 1}
"""A small fit: coarse model vertices, few points and iterations."""

WIDTH, HEIGHT, FOCAL = 160, 120, 150.0


def _world_from_camera(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """An optical camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    forward = (target - eye) / np.linalg.norm(target - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    pose = np.eye(4)
    pose[:3, :3] = np.stack([right, down, forward], axis=1)
    pose[:3, 3] = eye
    return pose


def _project(points: np.ndarray, world_from_camera: np.ndarray, k: np.ndarray) -> np.ndarray:
    camera = (points - world_from_camera[:3, 3]) @ world_from_camera[:3, :3]
    return camera[:, :2] / camera[:, 2:] * [k[0, 0], k[1, 1]] + k[:2, 2]


def synthetic_frames(
    shape: BodyShape,
    *,
    count: int = 4,
    seed: int = 0,
    keypoints: bool = True,
    points: int = 150,
    orbit_rad: float = 2 * math.pi,
    start_rad: float = 0.0,
    depth_noise_m: float = 0.0,
):
    """FitFrames of an anny body walking past cameras spread over ``orbit_rad`` around it from
    ``start_rad`` (world frame; the body turns 0.3 rad a frame from facing +x): its own surface
    points in the camera's sight (moved along their rays by ``depth_noise_m`` RMS), silhouette, and
    the keypoints the truth detector would call visible (exact)."""
    from ppacap.bodyfit.observations import FitFrame, outside_distance

    rng = np.random.default_rng(seed)
    body = body_model(shape)
    k = np.array([[FOCAL, 0.0, WIDTH / 2], [0.0, FOCAL, HEIGHT / 2], [0.0, 0.0, 1.0]])
    frames, truth = [], []
    for i in range(count):
        pose = gait_pose(0.15 * i, stride_m=1.2, leg_m=body.leg_length_m, stepping=False)
        yaw = 0.3 * i
        world_from_actor = np.eye(4)
        world_from_actor[:3, :3] = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        world_from_actor[:3, 3] = [0.3 * i, 0.0, pose.hip_drop_m]
        vertices, kps = body.pose(pose.rotvecs[None])
        vertices = vertices[0] @ world_from_actor[:3, :3].T + world_from_actor[:3, 3]
        kps = kps[0] @ world_from_actor[:3, :3].T + world_from_actor[:3, 3]
        angle = start_rad + orbit_rad * i / count
        centre = world_from_actor[:3, 3] + [0.0, 0.0, 0.9]
        camera = _world_from_camera(centre + [4.0 * math.cos(angle), 4.0 * math.sin(angle), 0.8], centre)
        pixels = _project(vertices, camera, k)
        fine = np.zeros((4 * HEIGHT, 4 * WIDTH), dtype=np.uint8)  # drawn at 4x and averaged: fillPoly alone fills every touched pixel
        cv2.fillPoly(fine, list(np.round(pixels[body.triangles] * 32).astype(np.int32)), 255, shift=3)
        mask = cv2.resize(fine, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA) >= 128
        normals = np.zeros_like(vertices)
        a, b, c = (vertices[body.triangles[:, j]] for j in range(3))
        for j in range(3):
            np.add.at(normals, body.triangles[:, j], np.cross(b - a, c - a))
        facing = np.flatnonzero((((camera[:3, 3] - vertices) * normals).sum(1) > 0) & _in_sight(vertices, body.triangles, camera[:3, 3]))
        chosen = vertices[rng.choice(facing, min(points, len(facing)), replace=False)] if points else np.zeros((0, 3))
        rays = chosen - camera[:3, 3]
        chosen = chosen + rays / np.linalg.norm(rays, axis=1, keepdims=True) * rng.normal(0.0, depth_noise_m, (len(chosen), 1))
        exact = KeypointNoise(sigma_px=0.0, dropout=0.0)
        seen = truth_keypoints(kps, vertices, body.triangles, k, camera, (WIDTH, HEIGHT), noise=exact, rng=np.random.default_rng(0))
        frames.append(
            FitFrame(
                stamp_ns=int(i * 1e9 / 15),
                points_m=chosen,
                outside_px=outside_distance(mask, 1),
                silhouette_scale=1,
                intrinsics=k,
                world_from_camera=camera,
                keypoints_px=_project(kps, camera, k),
                keypoint_weights=np.array([p.score for p in seen]) if keypoints else np.zeros(17),
                track_xy_m=world_from_actor[:2, 3] + rng.normal(0.0, 0.05, 2),
                track_yaw_rad=yaw + rng.normal(0.0, 0.1),
            )
        )
        truth.append(vertices)
    return frames, truth


def _in_sight(vertices: np.ndarray, triangles: np.ndarray, eye: np.ndarray) -> np.ndarray:
    """(V,) bool: whether the mesh leaves each of its vertices in sight of ``eye`` (within 1 cm)."""
    from ppacap.geometry.o3d import open3d

    o3d = open3d()
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices.astype(np.float32)), o3d.core.Tensor(triangles.astype(np.uint32)))
    offsets = vertices - eye
    distance = np.linalg.norm(offsets, axis=1)
    rays = np.hstack([np.broadcast_to(eye, offsets.shape), offsets / distance[:, None]]).astype(np.float32)
    return scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy() >= distance - 0.01


def _vertex_error_mm(fit, frames, truth) -> float:
    from ppacap.bodyfit.fit import posed_vertices

    fitted = posed_vertices(fit, [f.stamp_ns for f in frames])
    return float(np.mean([np.linalg.norm(a - b, axis=1).mean() for a, b in zip(fitted, truth, strict=True)]) * 1000)


def test_reduced_posing_equals_anny(body):
    """The fit's 12-bone forward kinematics and collapsed skinning give anny's own vertices and keypoints."""
    import torch

    from ppacap.bodyfit.skeleton import PosableBody
    from ppacap.sim.body import ACTOR_FROM_ANNY_ROTATION

    shape = BodyShape(gender=0.9, height=0.7, weight=0.3)
    subset = np.arange(0, 13718, 7)
    posable = PosableBody(subset)
    phenotypes = torch.tensor([getattr(shape, name) for name in PHENOTYPES], dtype=torch.float64)
    normals, ground_offset_m = posable.reference_normals(phenotypes)
    state = posable.shape_state(phenotypes, normals)
    rotvecs = np.random.default_rng(1).normal(0.0, 0.4, (3, 12, 3))
    posed = posable.pose_anny(state, torch.from_numpy(rotvecs))
    reference = body_model(shape)
    vertices, keypoints = reference.pose(rotvecs)
    assert ground_offset_m == pytest.approx(reference.ground_offset_m, abs=1e-12)
    offset = np.array([0.0, 0.0, reference.ground_offset_m])
    np.testing.assert_allclose(posed.vertices.numpy(), ((vertices - offset) @ ACTOR_FROM_ANNY_ROTATION)[:, subset], atol=1e-9)
    np.testing.assert_allclose(posed.keypoints.numpy(), (keypoints - offset) @ ACTOR_FROM_ANNY_ROTATION, atol=1e-3)


def test_fit_recovers_a_body_anny_generated(body):
    """From the tracker's rough pose and the average shape, the fit finds a tall body's poses and size."""
    from ppacap.bodyfit.fit import BodyFitParams, fit_body

    truth_shape = BodyShape(height=0.85, gender=0.8)
    frames, truth = synthetic_frames(truth_shape)
    fit = fit_body(frames, BodyFitParams(**FAST))
    start = fit_body(frames, BodyFitParams(**{**FAST, "shape_iterations": 0, "pose_iterations": 0}))
    error_mm, start_mm = _vertex_error_mm(fit, frames, truth), _vertex_error_mm(start, frames, truth)
    assert error_mm < 30.0 and error_mm < start_mm / 5, (error_mm, start_mm)
    assert abs(body_model(fit.shape).height_m - body_model(truth_shape).height_m) < 0.03
    assert all(p.fitted for p in fit.poses)


def test_further_pose_rounds_bring_the_poses_closer(body):
    """Each further pose round restarts from the last one's poses on its smoothed path: a short
    first round is left far from the truth, and the rounds after it close much of the gap."""
    from ppacap.bodyfit.fit import BodyFitParams, fit_body

    frames, truth = synthetic_frames(BodyShape())
    short = {**FAST, "shape_iterations": 0, "pose_iterations": 10}
    once = fit_body(frames, BodyFitParams(**short, pose_rounds=0))
    rounds = fit_body(frames, BodyFitParams(**short, pose_rounds=3))
    assert once.shape == rounds.shape, "the rounds refit the poses, not the shape"
    once_mm, rounds_mm = _vertex_error_mm(once, frames, truth), _vertex_error_mm(rounds, frames, truth)
    assert rounds_mm < 0.8 * once_mm, (rounds_mm, once_mm)


def test_the_walking_prior_keeps_hinges_hinges_and_soles_level_where_the_views_cannot(body):
    """From a few points and no keypoints a knee's or elbow's sideways turn and a foot's pitch are
    barely seen; the walking prior (WALKING_SD_DEG: a hinge turns a few degrees off its axis, the
    hips tens about theirs; FOOT_LEVEL_SD_DEG: a sole stays near level) keeps them small, where
    without it they wander."""
    from ppacap.bodyfit.fit import BodyFitParams, fit_body
    from ppacap.sim.gait import DRIVEN_BONES

    frames, _ = synthetic_frames(BodyShape(), count=4, keypoints=False, points=40)
    hinges = [DRIVEN_BONES.index(b) for b in ("lowerleg01.L", "lowerleg01.R", "lowerarm01.L", "lowerarm01.R")]
    soles = [[DRIVEN_BONES.index(b) for b in ("root", f"upperleg01.{side}", f"lowerleg01.{side}", f"foot.{side}")] for side in "LR"]

    def rms_deg(weight: float) -> tuple[float, float]:
        """The hinges' sideways turn and the soles' pitch (RMS over the poses, degrees)."""
        poses = fit_body(frames, BodyFitParams(**FAST, pose_prior_weight=weight)).poses
        sideways = np.mean([p.rotvecs[hinges, 1] ** 2 for p in poses])
        pitch = np.mean([[p.rotvecs[chain, 0].sum() ** 2 for chain in soles] for p in poses])
        return float(np.degrees(np.sqrt(sideways))), float(np.degrees(np.sqrt(pitch)))

    (sideways, pitch), (sideways_free, pitch_free) = rms_deg(BodyFitParams().pose_prior_weight), rms_deg(0.0)
    assert sideways < 0.2 * sideways_free, (sideways, sideways_free)
    assert pitch < 0.5 * pitch_free, (pitch, pitch_free)


def test_the_occlusion_test_keeps_the_surface_in_front():
    """Of two overlapping sheets of vertices 0.3 m apart in depth, the back one is hidden where the
    front one covers it and kept beside it; a tilted sheet (a surface seen at a slant) stays whole;
    vertices off the image do not break it."""
    import torch

    from ppacap.bodyfit.fit import unoccluded

    rng = np.random.default_rng(3)
    focal, spacing_m = 500.0, 0.03
    front = rng.uniform(-0.3, 0.3, (800, 2))
    back = rng.uniform(-0.3, 0.9, (1600, 2))
    slant = rng.uniform(-0.3, 0.3, (800, 2))
    camera = np.concatenate(
        [
            np.column_stack([front, np.full(800, 4.0)]),
            np.column_stack([back, np.full(1600, 4.3)]),
            np.column_stack([slant + [0.0, 1.5], 5.0 + 0.5 * slant[:, 0]]),  # turned 27 degrees from the camera
            [[40.0, 0.0, 4.0], [0.0, -30.0, 4.0]],  # off the image
        ]
    )
    pixels = camera[:, :2] / camera[:, 2:] * focal + [320.0, 240.0]
    kept = unoccluded(
        torch.tensor(pixels[None]),
        torch.tensor(camera[None, :, 2]),
        torch.tensor([focal]),
        torch.tensor([640.0, 480.0]),
        spacing_m=spacing_m,
    )[0].numpy()
    covered = np.all(np.abs(back) < 0.22 * 4.3 / 4.0, axis=1)  # behind the front sheet, a cell or more inside its rim
    beside = np.any(back > 0.34 * 4.3 / 4.0, axis=1)
    assert kept[:800].all() and kept[2400:3200].all()
    assert not kept[800:2400][covered].any()
    assert kept[800:2400][beside].mean() > 0.95


def test_the_root_path_smoothing_follows_a_curved_walk_and_damps_each_frames_error():
    """On a circle walked at the circle scenario's pace, a precise path stays on the circle (a local
    line would cut it by 4.4 mm) and the heading on its tangent; where each frame errs by 6 cm (a
    perturbed flight's order), the smoothing takes out more of it than a quadratic could (0.72 of
    the error left); fewer than three values are left as they are."""
    from ppacap.bodyfit.fit import smooth_path

    radius_m, omega_rad_s = 4.0, 0.25
    times_s = np.arange(0.0, 30.0, 0.2)
    angle = omega_rad_s * times_s
    xy = radius_m * np.column_stack([np.cos(angle), np.sin(angle)])
    heading = angle + math.pi / 2
    smooth_xy, smooth_heading = smooth_path(times_s, xy, heading, half_window_s=0.5)
    assert np.abs(np.linalg.norm(smooth_xy, axis=1) - radius_m).max() < 1e-3
    assert np.abs(smooth_heading - heading).max() < 1e-3

    rng = np.random.default_rng(0)
    noise_xy, noise_yaw = rng.normal(0.0, 0.06, xy.shape), rng.normal(0.0, 0.02, len(times_s))
    noisy_xy, noisy_heading = smooth_path(times_s, xy + noise_xy, heading + noise_yaw, half_window_s=0.5)
    assert np.std(noisy_xy - xy) < 0.62 * np.std(noise_xy)
    assert np.std(noisy_heading - heading) < 0.62 * np.std(noise_yaw)

    few_xy, few_heading = smooth_path(times_s[:2], xy[:2], heading[:2], half_window_s=0.5)
    assert np.array_equal(few_xy, xy[:2]) and np.array_equal(few_heading, heading[:2])


def test_silhouette_edge_points_lie_on_the_edge_and_face_out():
    """A disc's edge points lie on its circle, with radial normals; none where the image's border cuts it."""
    from ppacap.bodyfit.observations import EDGE_BORDER_PX, EDGE_POINTS, outside_distance, silhouette_edge

    rows, cols = np.mgrid[:240, :320]
    centre, radius = np.array([40.3, 100.7]), 60.0
    disc = np.hypot(cols + 0.5 - centre[0], rows + 0.5 - centre[1]) < radius  # cut by the left border
    at, normal = silhouette_edge(outside_distance(disc, 1), 1)
    assert 0.8 * EDGE_POINTS <= len(at) <= EDGE_POINTS
    offset = at - centre
    distance = np.linalg.norm(offset, axis=1)
    assert np.abs(distance - radius).max() < 0.6, np.abs(distance - radius).max()
    assert np.all((normal * offset).sum(1) / distance > 0.9)  # radial
    assert at[:, 0].min() >= EDGE_BORDER_PX


def test_the_edge_term_fills_the_silhouette_the_points_leave_unfilled(body):
    """Seen from one side with stereo-like depth noise, the points hardly tell a heavy body from a
    thin one and the outside term never widens the body: the fit leaves part of the silhouette
    uncovered. The edge term makes the fitted body fill it (and a little beyond: its vertices
    nearest the edge lie inside the model's outline; docs/reconstruction.md)."""
    from ppacap.bodyfit.fit import BodyFitParams, fit_body, posed_vertices

    frames, _ = synthetic_frames(BodyShape(weight=0.85), count=4, orbit_rad=0.3, depth_noise_m=0.03)
    triangles = body_model(BodyShape()).triangles

    def fitted(edge_weight: float) -> tuple[float, float]:
        """The fitted weight and the share of the silhouette's pixels the fitted body leaves uncovered."""
        params = BodyFitParams(**{**FAST, "vertex_spacing_m": BodyFitParams().vertex_spacing_m}, edge_weight=edge_weight)
        fit = fit_body(frames, params)
        uncovered = []
        for frame, vertices in zip(frames, posed_vertices(fit, [f.stamp_ns for f in frames]), strict=True):
            pixels = _project(vertices, frame.world_from_camera, frame.intrinsics)
            fine = np.zeros((4 * HEIGHT, 4 * WIDTH), dtype=np.uint8)
            cv2.fillPoly(fine, list(np.round(pixels[triangles] * 32).astype(np.int32)), 255, shift=3)
            model = cv2.resize(fine, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA) >= 128
            silhouette = frame.outside_px < 0
            uncovered.append((silhouette & ~model).sum() / silhouette.sum())
        return fit.shape.weight, float(np.mean(uncovered))

    (weight, uncovered), (weight_without, uncovered_without) = fitted(BodyFitParams().edge_weight), fitted(0.0)
    assert uncovered < 0.6 * uncovered_without, (uncovered, uncovered_without)
    assert weight > weight_without + 0.1, (weight, weight_without)


def test_a_limb_the_body_hides_is_not_pulled_onto_the_body_in_front(body, monkeypatch):
    """Seen from its left side, the right hand is hidden behind the body: without the occlusion test
    the depth points and the silhouette's edge of the body in front take the hand's vertices and pull
    it out of place; with it, the hand stays nearer where it is."""
    import ppacap.bodyfit.fit as fit_module

    frames, truth = synthetic_frames(BodyShape(), count=4, orbit_rad=1.2, start_rad=math.pi / 2, depth_noise_m=0.01)
    hand = np.array([label.endswith(".R") and label.startswith(("wrist", "metacarpal", "finger")) for label in body.dominant_bones])

    def hand_error_mm() -> float:
        fit = fit_module.fit_body(
            frames, fit_module.BodyFitParams(**{**FAST, "vertex_spacing_m": fit_module.BodyFitParams().vertex_spacing_m})
        )
        fitted = fit_module.posed_vertices(fit, [f.stamp_ns for f in frames])
        return float(np.mean([np.linalg.norm(a[hand] - b[hand], axis=1).mean() for a, b in zip(fitted, truth, strict=True)]) * 1000)

    with_test = hand_error_mm()
    monkeypatch.setattr(fit_module, "OCCLUSION_TOLERANCE_SPACINGS", math.inf)
    without = hand_error_mm()
    assert with_test < 0.8 * without, (with_test, without)


def test_fit_is_deterministic_and_interpolates_the_frames_between(body):
    from ppacap.bodyfit.fit import BodyFitParams, fit_body

    frames, _ = synthetic_frames(BodyShape(), count=5)
    params = BodyFitParams(**{**FAST, "frame_step": 2, "shape_iterations": 5, "pose_iterations": 5})
    first, second = fit_body(frames, params), fit_body(frames, params)
    assert first.shape == second.shape
    for a, b in zip(first.poses, second.poses, strict=True):
        assert np.array_equal(a.world_from_actor, b.world_from_actor) and np.array_equal(a.rotvecs, b.rotvecs)
    assert [p.fitted for p in first.poses] == [True, False, True, False, True]
    middle = first.poses[1].world_from_actor[:3, 3]
    assert np.allclose(middle, (first.poses[0].world_from_actor[:3, 3] + first.poses[2].world_from_actor[:3, 3]) / 2)


def test_degenerate_frames_give_finite_poses_and_a_warning(body):
    """No keypoints and only a handful of depth points (or none): the fit stays finite and says so."""
    from ppacap.bodyfit.fit import BodyFitParams, fit_body

    frames, _ = synthetic_frames(BodyShape(), count=3, keypoints=False, points=5)
    frames[1].points_m = np.zeros((0, 3))
    fit = fit_body(frames, BodyFitParams(**{**FAST, "shape_iterations": 5, "pose_iterations": 5}))
    assert all(np.isfinite(p.world_from_actor).all() and np.isfinite(p.rotvecs).all() for p in fit.poses)
    assert all(0.0 <= getattr(fit.shape, name) <= 1.0 for name in PHENOTYPES)
    assert any("keypoints" in w for w in fit.warnings)


def test_too_few_usable_frames_is_a_clear_error(body):
    from ppacap.bodyfit.fit import BodyFitParams, fit_body

    frames, _ = synthetic_frames(BodyShape(), count=2)
    with pytest.raises(PpacapError, match="too few usable frames for a body fit: 2 < 3"):
        fit_body(frames, BodyFitParams(**FAST))


def test_a_recording_without_a_track_has_no_usable_frames(short_flight, tmp_path):
    """The fit reads only what a real flight records; a recording lacking the track cannot be fitted."""
    from ppacap import topics
    from ppacap.artifacts.container import ArtifactReader, RecordingWriter
    from ppacap.bodyfit.fit import BodyFitParams, fit_flight

    flight = short_flight[0]
    stripped = tmp_path / "no-track.mcap"
    with RecordingWriter(stripped) as writer:
        for raw in ArtifactReader(flight).messages():
            if raw.topic != topics.ACTOR_TRACK:
                writer.write_raw(
                    raw.topic, schema_name=raw.schema_name, schema_data=raw.schema_data, data=raw.data, log_time_ns=raw.log_time_ns
                )
    with pytest.raises(PpacapError, match="too few usable frames"):
        fit_flight(stripped, BodyFitParams(**FAST))
