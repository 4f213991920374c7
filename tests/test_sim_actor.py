"""The simulated actor: paths, gait sanity, exact regeneration from ActorTruth."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ppacap.messages.ppacap import COCO_KEYPOINTS, ActorTruth
from ppacap.sim.actor import Actor, regenerate
from ppacap.sim.body import BodyModel, BodyShape, triangle_normals, vertex_normals
from ppacap.sim.gait import DUTY
from ppacap.sim.path import MAX_SPEED_MPS, ActorPath, Scenario, SegmentKind

KP = {name: i for i, name in enumerate(COCO_KEYPOINTS)}


def walk(body: BodyModel, scenario: Scenario, *, seconds: float = 4.0, speed: float = 1.2, rate_hz: float = 30.0, seed: int = 0):
    path = ActorPath.build(scenario, duration_s=seconds, speed_mps=speed, seed=seed, leg_length_m=body.leg_length_m)
    return Actor(path, body).frames([int(i * 1e9 / rate_hz) for i in range(int(seconds * rate_hz))])


def body_heading(frame) -> float:
    """Facing direction from the shoulder and hip lines (forward is the lateral axis turned -90 degrees)."""
    k = frame.keypoints_m
    lateral = (k[KP["left_shoulder"]] - k[KP["right_shoulder"]]) + (k[KP["left_hip"]] - k[KP["right_hip"]])
    return math.atan2(-lateral[0], lateral[1])


def angle_deg(a: float, b: float) -> float:
    return abs(math.degrees((a - b + math.pi) % (2 * math.pi) - math.pi))


def test_the_mesh_regenerated_from_actor_truth_is_the_rendered_one(body):
    for frame in walk(body, Scenario.CIRCLE, seconds=1.0)[::7]:
        truth = ActorTruth.from_json_bytes(frame.truth(body).to_json_bytes())
        vertices, triangles = regenerate(truth)
        assert np.array_equal(vertices, frame.vertices_m), "bit for bit"
        assert np.array_equal(triangles, body.triangles)


def test_frames_carry_outward_normals(body):
    """Unit normals pointing out: the divergence theorem with them gives the body's positive volume."""
    frame = walk(body, Scenario.LINE, seconds=0.2)[0]
    corners = frame.vertices_m[frame.triangles]
    areas = np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1) / 2
    assert np.allclose(np.linalg.norm(frame.normals, axis=1), 1.0)
    volume_m3 = (areas * (frame.normals * corners.mean(1)).sum(1)).sum() / 3
    assert 0.04 < volume_m3 < 0.12


def test_regeneration_builds_the_body_shape_it_is_told(body):
    tall = BodyModel(BodyShape(height=0.9))
    frame = Actor(ActorPath.build(Scenario.LINE, duration_s=1.0, leg_length_m=tall.leg_length_m), tall).frames([0])[0]
    vertices, _ = regenerate(frame.truth(tall))
    assert np.array_equal(vertices, frame.vertices_m)
    assert tall.height_m > body.height_m + 0.05


def test_stance_feet_do_not_slide(body):
    frames = walk(body, Scenario.LINE, speed=1.2)
    for side, offset in (("left_ankle", 0.0), ("right_ankle", 0.5)):
        stance, travels = [], []
        for frame in frames:
            if (frame.state.gait_phase + offset) % 1.0 < DUTY * 0.9:
                stance.append(frame.keypoints_m[KP[side], :2])
            elif stance:
                travels.append(np.ptp(np.array(stance), axis=0).max())
                stance = []
        assert len(travels) >= 3
        assert max(travels) < 0.05, f"{side} slides {max(travels):.3f} m in a stance"


@pytest.mark.parametrize("scenario", [Scenario.LINE, Scenario.CIRCLE, Scenario.WAYPOINTS])
def test_the_body_faces_the_walking_direction(body, scenario):
    frames = [f for f in walk(body, scenario, seconds=6.0, rate_hz=10.0, seed=2) if f.state.kind is SegmentKind.WALK]
    errors = [angle_deg(body_heading(f), f.state.yaw_rad) for f in frames]
    assert len(errors) > 20 and max(errors) < 5.0
    positions = np.array([f.state.xy_m for f in frames])
    tangents = np.diff(positions, axis=0)
    moving = np.linalg.norm(tangents, axis=1) > 1e-3
    path_yaw = np.arctan2(tangents[moving, 1], tangents[moving, 0])
    state_yaw = np.array([f.state.yaw_rad for f in frames[:-1]])[moving]
    assert max(angle_deg(a, b) for a, b in zip(path_yaw, state_yaw)) < 5.0, "heading = walking direction"


def test_gait_swings_legs_and_arms_in_counter_phase(body):
    frames = walk(body, Scenario.LINE, speed=1.3, seconds=2.0)
    forward = np.array([f.state.yaw_rad for f in frames])
    assert np.allclose(forward, 0.0)
    knee = np.array([f.keypoints_m[KP["left_ankle"], 0] - f.keypoints_m[KP["left_hip"], 0] for f in frames])
    wrist = np.array([f.keypoints_m[KP["right_wrist"], 0] - f.keypoints_m[KP["right_shoulder"], 0] for f in frames])
    assert np.ptp(knee) > 0.4, "the left foot swings fore and aft"
    assert np.corrcoef(knee, wrist)[0, 1] > 0.7, "the right arm swings with the left leg"
    heights = np.array([f.vertices_m[:, 2].min() for f in frames])
    assert heights.max() < 0.01 and heights.min() > -0.01, "a foot is always on the ground, none sinks into it"


def test_standing_and_turning_in_place(body):
    frames = walk(body, Scenario.STOP_AND_TURN, seconds=6.0, rate_hz=10.0)
    kinds = {f.state.kind for f in frames}
    assert {SegmentKind.WALK, SegmentKind.STAND, SegmentKind.TURN} <= kinds
    turning = [f for f in frames if f.state.kind is SegmentKind.TURN]
    assert np.ptp([f.state.xy_m for f in turning], axis=0).max() < 1e-9, "turns in place"
    assert np.ptp([f.state.yaw_rad for f in turning]) > 0.5


def test_paths_have_their_geometry():
    line = ActorPath.build(Scenario.LINE, duration_s=5.0, speed_mps=1.0)
    assert line.state(3.0).xy_m == pytest.approx([3.0, 0.0])
    circle = ActorPath.build(Scenario.CIRCLE, duration_s=30.0, speed_mps=1.0, radius_m=4.0)
    points = np.array([circle.state(t).xy_m for t in np.linspace(0, 25, 50)])
    centre = np.array([0.0, 4.0])
    assert np.linalg.norm(points - centre, axis=1) == pytest.approx(np.full(50, 4.0))
    a = ActorPath.build(Scenario.WAYPOINTS, duration_s=20.0, seed=5)
    b = ActorPath.build(Scenario.WAYPOINTS, duration_s=20.0, seed=5)
    c = ActorPath.build(Scenario.WAYPOINTS, duration_s=20.0, seed=6)
    assert a.segments == b.segments and a.segments != c.segments
    with pytest.raises(ValueError, match="outside"):
        ActorPath.build(Scenario.LINE, duration_s=1.0, speed_mps=MAX_SPEED_MPS + 0.1)


def test_body_geometry_and_colors(body):
    assert body.triangles.shape == (27420, 3)
    assert 1.5 < body.height_m < 1.9
    vertices, keypoints = body.pose(np.zeros((1, 12, 3)))
    assert vertices.shape == (1, 13718, 3) and keypoints.shape == (1, 17, 3)
    assert vertices[0, :, 2].min() == pytest.approx(0.0, abs=1e-9)
    a, b, c = (vertices[0][body.triangles[:, i]] for i in range(3))
    volume_m3 = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6
    assert 0.04 < volume_m3 < 0.12, "closed, counter-clockwise (outward) winding: a body's volume"
    assert np.allclose(np.linalg.norm(triangle_normals(vertices[0], body.triangles), axis=1), 1.0)
    assert keypoints[0, KP["nose"], 0] > keypoints[0, KP["left_ear"], 0], "the actor faces +x"
    assert keypoints[0, KP["left_hip"], 1] > keypoints[0, KP["right_hip"], 1], "its left is +y"
    assert len(np.unique(body.vertex_colors.reshape(-1, 3) // 32, axis=0)) > 10, "textured"


def test_vertex_normals_point_outward_on_a_sphere_for_a_batch_of_meshes():
    """Area-weighted vertex normals of a closed counter-clockwise mesh point away from its centre, batch by batch."""
    import open3d as o3d

    sphere = o3d.geometry.TriangleMesh.create_sphere(radius=0.3, resolution=12)
    vertices, triangles = np.asarray(sphere.vertices), np.asarray(sphere.triangles)
    batch = np.stack([vertices, 2.0 * vertices + [1.0, -2.0, 0.5]])
    normals = vertex_normals(batch, triangles)
    assert normals.shape == batch.shape
    radial = vertices / np.linalg.norm(vertices, axis=1, keepdims=True)
    assert np.einsum("ij,ij->i", normals[0], radial).min() > 0.99
    assert np.allclose(normals[1], normals[0])


def test_the_body_cache_is_built_by_one_process_at_a_time(tmp_path, monkeypatch):
    """While anny builds its cache the lock is exclusive; once the cache exists, loads share it."""
    import fcntl

    from ppacap.sim.body import _anny, _anny_cache_lock

    root = tmp_path / "anny"
    monkeypatch.setattr(_anny().paths, "_ANNY_CACHE_DIR", [root])

    def others_may(mode: int) -> bool:
        with open(tmp_path / "anny.lock") as other:  # another open file: locks conflict as between processes
            try:
                fcntl.flock(other, mode | fcntl.LOCK_NB)
            except BlockingIOError:
                return False
            return True

    with _anny_cache_lock():
        assert not others_may(fcntl.LOCK_SH), "a cache being built must not be read"
    (root / "v1").mkdir(parents=True)
    (root / "v1" / "model.pth").write_bytes(b"cached")
    with _anny_cache_lock():
        assert others_may(fcntl.LOCK_SH) and not others_may(fcntl.LOCK_EX)


def test_the_mesh_preview_is_decimated_once_then_read_from_the_cache(tmp_path, monkeypatch):
    """Decimating costs every simulated flight half a second of start-up, so its result is cached;
    what the cache gives back is what decimating gives, and a damaged entry is decimated again."""
    monkeypatch.setenv("PPACAP_CACHE_DIR", str(tmp_path))
    shape = BodyShape(height=0.7)
    first = BodyModel(shape)
    (entry,) = (tmp_path / "body-preview").glob("*.npz")

    def decimate_again(*_: object) -> None:
        raise AssertionError("decimated although the cache holds the preview")

    with monkeypatch.context() as patched:
        patched.setattr(BodyModel, "_decimated", decimate_again)
        cached = BodyModel(shape)
    assert np.array_equal(cached.preview_vertex_index, first.preview_vertex_index)
    assert np.array_equal(cached.preview_triangles, first.preview_triangles)
    entry.write_bytes(b"damaged")
    again = BodyModel(shape)
    assert np.array_equal(again.preview_triangles, first.preview_triangles) and entry.stat().st_size > 100
