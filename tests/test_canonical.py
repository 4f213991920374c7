"""The whole-body model: fusing coloured clouds of a body dressed with a known offset field
recovers the field and the colours, the posed model matches the dressed surface, the meshes read
back, the four-view figure shows four views, and the fusion is deterministic."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ppacap.bodyfit.canonical import CanonicalParams, four_view_figure, fuse_canonical, write_mesh
from ppacap.bodyfit.fit import BodyFit, FittedPose
from ppacap.errors import PpacapError
from ppacap.geometry.metrics import chamfer_mm, surface_samples
from ppacap.reconstruction.fusion import FrameCloud
from ppacap.sim.body import BodyShape, body_model, vertex_normals
from ppacap.sim.gait import gait_pose, standing_pose

NOISE_M = 0.005
PIXEL_M = 0.01
"""The synthetic cameras' footprint at the body: one point per square centimetre, as a 640x480 camera at 4 m."""


def _yaw(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _offset_field(shape: BodyShape) -> np.ndarray:
    """A smooth field of up to +2 cm around the chest (the standing body's height 1.05-1.45 m), 0 elsewhere."""
    rest, _ = body_model(shape).pose(standing_pose().rotvecs[None])
    return 0.02 * np.exp(-(((rest[0, :, 2] - 1.25) / 0.1) ** 4))


def _poses(shape: BodyShape, count: int) -> list[FittedPose]:
    body = body_model(shape)
    poses = []
    for i in range(count):
        gait = gait_pose(0.2 * i, stride_m=1.2, leg_m=body.leg_length_m, stepping=False)
        world_from_actor = np.eye(4)
        world_from_actor[:3, :3] = _yaw(0.4 * i)
        world_from_actor[:3, 3] = [0.5 * i, 0.1 * i, gait.hip_drop_m]
        poses.append(FittedPose(stamp_ns=(i + 1) * 10**8, world_from_actor=world_from_actor, rotvecs=gait.rotvecs, fitted=True))
    return poses


def _dressed(shape: BodyShape, poses: list[FittedPose], offsets: np.ndarray) -> list[np.ndarray]:
    """The true surface: the posed body plus ``offsets`` along its posed vertex normals, world frame."""
    body = body_model(shape)
    vertices, _ = body.pose(np.stack([p.rotvecs for p in poses]))
    vertices = vertices + offsets[:, None] * vertex_normals(vertices, body.triangles)
    return [v @ p.world_from_actor[:3, :3].T + p.world_from_actor[:3, 3] for v, p in zip(vertices, poses, strict=True)]


def _view(vertices: np.ndarray, triangles: np.ndarray, colors: np.ndarray, eye: np.ndarray, stamp_ns: int, rng) -> FrameCloud:
    """What a camera at ``eye`` sees of a mesh: dense surface samples facing it, the nearest per
    pixel-sized ray cell kept (a z-buffer), with Gaussian noise; colours interpolated."""
    a, b, c = (vertices[triangles[:, i]] for i in range(3))
    cross = np.cross(b - a, c - a)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    count = int(4 * area.sum() / PIXEL_M**2)
    face = rng.choice(len(triangles), count, p=area / area.sum())
    u, v = rng.random(count), rng.random(count)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    weights = np.stack([1 - u - v, u, v], axis=1)
    points = np.einsum("nk,nkj->nj", weights, vertices[triangles[face]])
    rgb = np.einsum("nk,nkj->nj", weights, colors[triangles[face]].astype(np.float64)) / 255.0
    ray = points - eye
    distance = np.linalg.norm(ray, axis=1)
    facing = np.einsum("ij,ij->i", cross[face], ray) < 0
    centre = vertices.mean(axis=0)
    forward = (centre - eye) / np.linalg.norm(centre - eye)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    depth = ray @ forward
    cell_x = np.floor(ray @ right / depth / (PIXEL_M / 4.0)).astype(np.int64)
    cell_y = np.floor(ray @ down / depth / (PIXEL_M / 4.0)).astype(np.int64)
    key = (cell_x - cell_x.min()) * 100_000 + (cell_y - cell_y.min())
    nearest = np.full(key.max() + 1, np.inf)
    np.minimum.at(nearest, key[facing], distance[facing])
    keep = facing & (distance <= nearest[key] + 1e-9)
    world_from_camera = np.eye(4)
    world_from_camera[:3, :3] = np.stack([right, down, forward], axis=1)
    world_from_camera[:3, 3] = eye
    noisy = points[keep] + rng.normal(0.0, NOISE_M, (int(keep.sum()), 3))
    return FrameCloud(stamp_ns, noisy, rgb[keep], world_from_camera, NOISE_M)


def synthetic_flight(shape: BodyShape, offsets: np.ndarray, *, poses: int = 4, cameras: int = 6, seed: int = 0):
    """Coloured clouds of the dressed body in a few poses, each seen from cameras around it at 3.5 m."""
    rng = np.random.default_rng(seed)
    body = body_model(shape)
    fitted = _poses(shape, poses)
    clouds = []
    for pose, vertices in zip(fitted, _dressed(shape, fitted, offsets), strict=True):
        centre = pose.world_from_actor[:3, 3] + [0.0, 0.0, 1.0]
        for j in range(cameras):
            angle = 2 * math.pi * j / cameras + 0.3 * pose.stamp_ns / 10**8
            eye = centre + [3.5 * math.cos(angle), 3.5 * math.sin(angle), 1.0 + 0.5 * (j % 2)]
            clouds.append(_view(vertices, body.triangles, body.vertex_colors, eye, pose.stamp_ns, rng))
    return clouds, BodyFit(shape=shape, poses=fitted)


@pytest.fixture(scope="module")
def fused():
    shape = BodyShape()
    offsets = _offset_field(shape)
    clouds, fit = synthetic_flight(shape, offsets)
    model = fuse_canonical(iter(clouds), fit)
    return model, offsets, clouds, fit


def test_fused_offsets_recover_the_field_on_seen_vertices_and_unseen_stay_on_the_fit(fused):
    model, offsets, _, _ = fused
    seen = model.seen
    assert 0.2 * len(seen) < seen.sum() < len(seen), "most of the visible body is seen, the soles and folds are not"
    error_m = model.offsets_m[seen] - offsets[seen]
    assert np.sqrt(np.mean(error_m**2)) < 0.003
    chest = seen & (offsets > 0.018)
    assert chest.sum() > 200 and abs(np.mean(model.offsets_m[chest]) - np.mean(offsets[chest])) < 0.002
    assert np.all(model.offsets_m[~seen] == 0.0) and np.all(model.weights[~seen] == 0.0)
    assert model.frames == 24 and model.skipped == 0


def test_fused_colours_recover_the_body_colours(fused):
    model, _, _, fit = fused
    truth = body_model(fit.shape).vertex_colors.astype(np.float64)
    seen = model.seen
    error = model.colors[seen].astype(np.float64) - truth[seen]
    assert np.sqrt(np.mean(error**2)) < 25.0, (
        "about the true colours' own per-vertex noise (10 per channel), blurred by the samples' spacing"
    )
    assert abs(np.mean(error)) < 3.0
    grey_error = np.sqrt(np.mean((128.0 - truth[seen]) ** 2))
    assert grey_error > 3 * np.sqrt(np.mean(error**2))


def test_posed_model_matches_the_dressed_surface_where_the_plain_body_does_not(fused):
    model, offsets, _, fit = fused
    shape, pose = fit.shape, fit.poses[2]
    truth = _dressed(shape, [pose], offsets)[0]
    posed = model.posed_vertices([pose])[0]
    triangles = model.triangles
    plain = _dressed(shape, [pose], np.zeros_like(offsets))[0]
    truth_samples = surface_samples(truth, triangles, 30_000, seed=1)
    fused_mm = chamfer_mm(surface_samples(posed, triangles, 30_000, seed=0), truth_samples)
    plain_mm = chamfer_mm(surface_samples(plain, triangles, 30_000, seed=0), truth_samples)
    seen = model.seen
    assert np.linalg.norm(posed - truth, axis=1)[seen].mean() < 0.003
    assert fused_mm < plain_mm
    assert model.posed_vertices([]) == []


def test_rest_vertices_stand_in_the_actor_frame_with_the_offsets(fused):
    model, _, _, fit = fused
    rest = model.rest_vertices()
    bare, _ = body_model(fit.shape).pose(standing_pose().rotvecs[None])
    moved = np.linalg.norm(rest - bare[0], axis=1)
    assert np.allclose(moved, np.abs(model.offsets_m))
    assert rest[:, 2].min() == pytest.approx(0.0, abs=0.03) and rest[:, 2].max() > 1.5


def test_clouds_without_a_pose_are_skipped(fused):
    _, _, clouds, fit = fused
    stray = FrameCloud(7, clouds[0].points_m, clouds[0].colors, clouds[0].world_from_camera)
    model = fuse_canonical([stray, *clouds[:6]], fit)
    assert model.skipped == 1 and model.frames == 6
    empty = fuse_canonical([], fit)
    assert not empty.seen.any() and np.all(empty.offsets_m == 0.0) and np.all(empty.colors == 128)


def test_fusion_is_deterministic(fused):
    model, _, clouds, fit = fused
    again = fuse_canonical(list(clouds), fit, CanonicalParams())
    assert np.array_equal(again.offsets_m, model.offsets_m)
    assert np.array_equal(again.colors, model.colors) and np.array_equal(again.weights, model.weights)


def _oriented(triangles: np.ndarray) -> set[tuple[int, ...]]:
    """Triangles as a set, each rotated to start at its smallest index (the winding kept)."""
    start = np.argmin(triangles, axis=1)
    rolled = np.stack([triangles[np.arange(len(triangles)), (start + k) % 3] for k in range(3)], axis=1)
    return set(map(tuple, rolled.tolist()))


@pytest.mark.parametrize("suffix", [".ply", ".glb"])
def test_meshes_read_back_with_their_vertices_triangles_and_colours(fused, tmp_path, suffix):
    from scipy.spatial import cKDTree

    from ppacap.geometry.o3d import open3d

    model = fused[0]
    path = write_mesh(model, tmp_path / f"body{suffix}")
    mesh = open3d().io.read_triangle_mesh(str(path))
    vertices = np.asarray(mesh.vertices)
    assert len(vertices) == len(model.offsets_m) and len(mesh.triangles) == len(model.triangles)
    rest = model.rest_vertices()
    expected = rest if suffix == ".ply" else rest[:, [1, 2, 0]]  # glTF: y up, the figure facing +z
    distance, index = cKDTree(expected).query(vertices)  # open3d's glTF reader reorders the vertices
    assert distance.max() < 1e-6 and len(set(index.tolist())) == len(index)
    assert _oriented(index[np.asarray(mesh.triangles)]) == _oriented(model.triangles)
    colors = np.rint(np.asarray(mesh.vertex_colors) * 255).astype(np.uint8)
    assert np.array_equal(colors, model.colors[index])
    assert path.read_bytes() == write_mesh(model, tmp_path / f"again{suffix}").read_bytes()


def test_a_mesh_of_another_kind_is_refused(fused, tmp_path):
    with pytest.raises(PpacapError, match=r"\.ply or \.glb"):
        write_mesh(fused[0], tmp_path / "body.obj")


def test_four_view_figure_shows_the_body_in_four_panels(fused, tmp_path):
    from PIL import Image

    model = fused[0]
    rest = model.rest_vertices()
    path = four_view_figure(rest, model.triangles, tmp_path / "views.png", colors=model.colors, title="whole-body model")
    values = four_view_figure(
        rest, model.triangles, tmp_path / "errors.png", values=1000 * np.abs(model.offsets_m), value_label="offset (mm)", title="offsets"
    )
    for png in (path, values):
        image = np.asarray(Image.open(png).convert("RGB")).astype(np.int64)
        body_rows = image[int(0.15 * len(image)) : int(0.9 * len(image))]
        width = image.shape[1] if png == path else int(0.9 * image.shape[1])  # the colour bar on the right
        for panel in range(4):
            part = body_rows[:, panel * width // 4 : (panel + 1) * width // 4]
            painted = np.any(np.abs(part - 255) > 30, axis=2).mean()
            assert 0.03 < painted < 0.6, f"panel {panel} of {png.name} shows a body"
    with pytest.raises(PpacapError):
        four_view_figure(rest, model.triangles, tmp_path / "none.png", title="neither")
