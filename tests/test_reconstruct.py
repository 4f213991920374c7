"""Reconstruction: colored ICP undoes pose errors, windows come out whole, bad input is one line."""

from __future__ import annotations

import csv
import dataclasses
import math
import re

import numpy as np
import pytest
from test_cli import assert_clean_error, invoke, run

from conftest import EXAMPLE, windows_only
from ppacap import topics
from ppacap.artifacts.container import ArtifactReader, RecordingWriter
from ppacap.evaluation.plots import png_title
from ppacap.geometry.o3d import o3d_cloud
from ppacap.messages.foxglove import PointCloud
from ppacap.messages.pointcloud import cloud_message, decode_cloud
from ppacap.messages.ppacap import BoundingBox, Detection, Keypoint2D, ReconWindow
from ppacap.pipeline.cache import CacheStore
from ppacap.pipeline.frames import FrameGrouper
from ppacap.pipeline.runner import run_stage
from ppacap.pipeline.stage import Envelope
from ppacap.reconstruction.fusion import ReconstructParams, _align, _Pyramid, ground_correction, mean_transform, perturb_pose, segment_box
from ppacap.stages.reconstruct import RECONSTRUCT, ReconstructProcessor
from ppacap.stages.trim import TRIM, TrimParams


@pytest.fixture(scope="module")
def example_frames():
    """The example flight's frames, grouped by instant."""
    grouper = FrameGrouper()
    frames = []
    for raw in ArtifactReader(EXAMPLE).messages(list(RECONSTRUCT.input_topics)):
        done = grouper.add(Envelope.from_raw(raw))
        if done is not None:
            frames.append(done)
    return frames


def _windows(path) -> list[ReconWindow]:
    return [m.decode() for m in ArtifactReader(path).messages([topics.RECON_WINDOW])]


def test_reconstruct_the_example_flight_with_ply_files_progress_in_windows_and_no_warnings(tmp_path, monkeypatch):
    from ppacap.cli import commands

    monkeypatch.setattr(commands, "PLAIN_EVERY_S", 0.5)  # a line every 5 s on this few seconds' run: every half second
    out, ply = tmp_path / "recon.mcap", tmp_path / "ply"
    result = invoke(
        "reconstruct", str(EXAMPLE), "-o", str(out), "--ply", str(ply), "--cache-dir", str(tmp_path / "c"), "--body.model", "none"
    )
    assert result.exit_code == 0, result.output
    # CliRunner's stderr is no terminal, as a log, nohup or CI is not: plain lines, in windows
    lines = result.stderr.splitlines()
    assert lines and all(re.fullmatch(r"reconstruct: \d+/10 windows, \d+:\d\d elapsed(, about \d+:\d\d left)?", line) for line in lines), (
        lines
    )
    assert "warning" not in result.stderr, "the shipped example's windows reconstruct without warnings (test_wholebody: its body model)"
    frames = sum(1 for _ in ArtifactReader(EXAMPLE).messages([topics.DEPTH]))
    windows = _windows(out)
    assert len(windows) == frames // 3
    assert all(len(w.frame_stamps_ns) == 3 and w.points > 1000 and not w.skipped for w in windows)
    assert all(w.stamp_ns == w.frame_stamps_ns[1] for w in windows), "a window is stamped at its middle frame"
    clouds = list(ArtifactReader(out).messages([topics.RECON_CLOUD]))
    assert [c.log_time_ns for c in clouds] == [w.stamp_ns for w in windows]
    points, colors = decode_cloud(clouds[0].decode())
    assert len(points) == windows[0].points and colors.min() >= 0 and colors.max() <= 1
    assert -0.05 < points[:, 2].min() and points[:, 2].max() < 2.0, "the actor's points, standing on the ground"
    assert len(list(ply.glob("window_*.ply"))) == len(windows)


def test_cloud_messages_round_trip():
    rng = np.random.default_rng(0)
    points = rng.normal(size=(100, 3)).astype(np.float32).astype(np.float64)
    colors = rng.integers(0, 256, size=(100, 3)) / 255.0
    message = PointCloud.model_validate_json(cloud_message(points, colors, stamp_ns=5).to_json_bytes())
    back_points, back_colors = decode_cloud(message)
    np.testing.assert_array_equal(back_points, points)
    np.testing.assert_allclose(back_colors, colors, atol=1e-12)


def test_colored_icp_undoes_a_pose_error(example_frames):
    """A frame's cloud moved by 3 cm and 2 degrees snaps back onto the unmoved cloud."""
    processor = ReconstructProcessor(ReconstructParams())
    cloud = processor._cloud(example_frames[10])
    rng = np.random.default_rng(1)
    for _ in range(3):
        wrong = perturb_pose(cloud.world_from_camera, rng, sigma_m=0.03, sigma_rad=math.radians(2.0))
        error = wrong @ np.linalg.inv(cloud.world_from_camera)
        moved = cloud.points_m @ error[:3, :3].T + error[:3, 3]
        params = ReconstructParams()
        source = _Pyramid(dataclasses.replace(cloud, points_m=moved), params.voxel_m)
        correction, fitness, _, _ = _align(source, _Pyramid(cloud, params.voxel_m), params)
        residual = correction @ error
        assert fitness > 0.9
        assert np.linalg.norm(residual[:3, 3] + residual[:3, :3] @ cloud.points_m.mean(0) - cloud.points_m.mean(0)) < 0.005
        assert math.degrees(math.acos(min(1.0, (np.trace(residual[:3, :3]) - 1) / 2))) < 0.5


def test_the_alignment_limits_pass_a_correct_alignment_and_reject_one_30_cm_off(example_frames):
    """At the example's 424x240 stereo noise (about 12 cm between two frames' filtered points at
    4 m: the noise is correlated, so the 5 x 5 depth mean leaves 81 % of it) the registration of
    consecutive frames passes; held 30 cm off sideways it matches too few points."""
    from ppacap.geometry.o3d import open3d
    from ppacap.reconstruction.fusion import Rejection, rejection

    params = ReconstructParams()
    processor = ReconstructProcessor(params)
    a, b = processor._cloud(example_frames[10]), processor._cloud(example_frames[11])
    source, target = o3d_cloud(a.points_m, a.colors), o3d_cloud(b.points_m, b.colors)
    correction, fitness, rmse_m, voxel_m = _align(_Pyramid(a, params.voxel_m), _Pyramid(b, params.voxel_m), params)
    noise_m = math.hypot(a.noise_m, b.noise_m)
    assert 0.08 < noise_m < 0.15
    assert rejection(fitness, rmse_m, voxel_m=voxel_m, noise_m=noise_m, params=params) is None
    registration = open3d().pipelines.registration
    for axis in (0, 1):
        off = correction.copy()
        off[axis, 3] += 0.30
        held = registration.evaluate_registration(source.voxel_down_sample(voxel_m), target.voxel_down_sample(voxel_m), 2 * voxel_m, off)
        found = rejection(held.fitness, held.inlier_rmse, voxel_m=voxel_m, noise_m=noise_m, params=params)
        assert found is Rejection.LOW_FITNESS, (axis, held.fitness)


def test_voxels_of_2_cm_do_not_reject_every_window(tmp_path):
    """The limits follow the voxel: at 2 cm (ICP reaching 8 cm) the example's windows pass too."""
    outcome = run_stage(RECONSTRUCT, windows_only(voxel_m=0.02), [EXAMPLE], tmp_path / "r.mcap", cache=CacheStore(tmp_path / "c"))
    windows = _windows(tmp_path / "r.mcap")
    assert len(windows) == 10 and all(all(w.accepted) for w in windows) and not outcome.warnings, outcome.summary


def test_ground_plane_restores_pitch_and_height(example_frames):
    from ppacap.messages.foxglove import CameraCalibration
    from ppacap.messages.images import decode_depth, decode_mask
    from ppacap.pipeline.frames import world_from_camera

    frame = example_frames[5]
    depth = decode_depth(frame.messages[topics.DEPTH])
    mask = decode_mask(frame.messages[topics.MASK])
    k = np.asarray(frame.get(topics.CALIBRATION, CameraCalibration).K).reshape(3, 3)
    exact = world_from_camera(frame)
    tilted = exact.copy()
    c, s = math.cos(math.radians(2.0)), math.sin(math.radians(2.0))
    tilted[:3, :3] = exact[:3, :3] @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])  # about the optical x axis
    tilted[2, 3] += 0.05
    fixed = ground_correction(depth, mask, k, tilted) @ tilted
    # The fit on this noisy 424x240 view carries its own bias of about 2 cm, the same from any
    # start; it is under 5 mm at 640x480 (see docs/reconstruction.md).
    reference = ground_correction(depth, mask, k, exact) @ exact
    assert abs(fixed[2, 3] - reference[2, 3]) < 0.01 and abs(fixed[2, 3] - exact[2, 3]) < 0.03
    assert math.degrees(math.acos(min(1.0, fixed[:3, 2] @ reference[:3, 2]))) < 0.2


def test_mean_transform_of_opposite_errors_is_the_identity():
    rng = np.random.default_rng(2)
    error = perturb_pose(np.eye(4), rng, sigma_m=0.05, sigma_rad=0.05)
    np.testing.assert_allclose(mean_transform([error, np.linalg.inv(error)]), np.eye(4), atol=5e-3)
    np.testing.assert_allclose(mean_transform([error, error]), error, atol=1e-12)


def test_segment_box_keeps_the_dominant_depth():
    depth = np.full((60, 80), 9.0, dtype=np.float32)
    depth[10:50, 30:50] = 4.0 + np.linspace(0, 0.3, 20)[None, :]  # the person, nearer than the wall
    depth[20:25, 35:40] = np.nan
    mask = segment_box(depth, (25, 5, 55, 55), tolerance_m=0.5)
    expected = np.zeros_like(mask)
    expected[10:50, 30:50] = True
    expected[20:25, 35:40] = False
    assert np.array_equal(mask, expected)


def test_detection_boxes_stand_in_for_a_missing_mask(tmp_path, example_frames):
    """Real flights have no mask: the detection box and its dominant depth segment the actor."""
    from ppacap.messages.images import decode_mask

    source = tmp_path / "no-mask.mcap"
    with RecordingWriter(source) as writer:
        for frame in example_frames:
            for topic, message in frame.messages.items():
                if topic != topics.MASK:
                    writer.write(topic, message, stamp_ns=frame.stamp_ns)
            if topics.MASK in frame.messages:
                rows, cols = np.nonzero(decode_mask(frame.messages[topics.MASK]))
                box = BoundingBox(x_min_px=cols.min(), y_min_px=rows.min(), x_max_px=cols.max() + 1, y_max_px=rows.max() + 1)
                keypoints = [Keypoint2D() for _ in range(17)]
                detection = Detection(stamp_ns=frame.stamp_ns, frame_id="camera", bbox=box, score=1.0, keypoints=keypoints)
                writer.write(topics.DETECTION, detection)
    run_stage(RECONSTRUCT, windows_only(), [source], tmp_path / "recon.mcap", cache=CacheStore(tmp_path / "c"))
    windows = _windows(tmp_path / "recon.mcap")
    assert len(windows) == len(example_frames) // 3 and all(w.points > 1000 for w in windows)


def test_truncated_flight_reconstructs_up_to_its_last_complete_chunk(tmp_path):
    data = EXAMPLE.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    out = tmp_path / "recon.mcap"
    outcome = run_stage(RECONSTRUCT, windows_only(), [cut], out, cache=CacheStore(tmp_path / "c"))
    assert any("truncated" in w for w in outcome.warnings)
    readable = sum(1 for _ in ArtifactReader(cut).messages([topics.DEPTH]))
    assert readable >= 6
    assert len(_windows(out)) == readable // 3


def test_windows_with_too_few_points_are_skipped_with_a_warning(tmp_path):
    outcome = run_stage(RECONSTRUCT, windows_only(min_points=10**7), [EXAMPLE], tmp_path / "r.mcap", cache=CacheStore(tmp_path / "c"))
    windows = _windows(tmp_path / "r.mcap")
    assert windows and all(w.skipped and "too few" in w.reason for w in windows)
    assert len(outcome.warnings) == len(windows)
    assert not list(ArtifactReader(tmp_path / "r.mcap").messages([topics.RECON_CLOUD]))


@pytest.mark.parametrize("dropped", [topics.DEPTH, topics.CALIBRATION, topics.COLOR, topics.MASK])
def test_a_flight_without_depth_calibration_color_or_mask_is_one_clear_error(tmp_path, dropped):
    kept = [t for t in RECONSTRUCT.input_topics if t != dropped]
    partial = tmp_path / "partial.mcap"
    run_stage(TRIM, TrimParams(topics=kept), [EXAMPLE], partial, cache=CacheStore(tmp_path / "c"))
    assert_clean_error(run("reconstruct", str(partial), "-o", str(tmp_path / "r.mcap"), "--cache-dir", str(tmp_path / "c")), dropped)
    assert not (tmp_path / "r.mcap").exists()


def test_eval_flight_scores_views_and_windows(tmp_path):
    recon = tmp_path / "recon.mcap"
    run_stage(RECONSTRUCT, windows_only(), [EXAMPLE], recon, cache=CacheStore(tmp_path / "c"))
    result = invoke("eval", "flight", str(EXAMPLE), str(recon), "-o", str(tmp_path / "eval"), "--every-n", "5", "--samples", "5000")
    assert result.exit_code == 0, result.output
    assert "reconstruction windows" in result.output
    rows = list(csv.DictReader((tmp_path / "eval" / "flight_scores.csv").open()))
    assert {r["source"] for r in rows} == {"frame", "window"}
    windows = [r for r in rows if r["source"] == "window"]
    assert len(windows) == len(_windows(recon))
    assert all(0 < float(r["coverage"]) < 0.5 and 0 < float(r["chamfer_mm"]) < 200 for r in rows)
    for figure in ("flight_coverage.png", "flight_trajectory.png"):
        assert png_title(tmp_path / "eval" / figure).startswith(f"ppacap eval flight {EXAMPLE.name} recon.mcap\n")


def test_path_smoother_removes_independent_pose_errors(example_frames):
    """A cloud walking at 1 m/s with a random 10 cm horizontal error per frame comes out on its path."""
    from ppacap.reconstruction.fusion import FrameCloud, PathSmoother

    base = ReconstructProcessor(ReconstructParams())._cloud(example_frames[10])
    rng = np.random.default_rng(3)
    smoother = PathSmoother(ReconstructParams())
    released, errors = [], {}
    for i in range(40):
        error = np.array([*rng.normal(scale=0.10, size=2), 0.0])
        walk = np.array([1.0, 0.2, 0.0]) * i / 15.0
        pose = base.world_from_camera.copy()
        pose[:3, 3] += walk + error
        stamp = i * 66_666_667
        errors[stamp] = error
        released += smoother.push(FrameCloud(stamp, base.points_m + walk + error, base.colors, pose))
    released += smoother.flush()
    assert [c.stamp_ns for c in released] == sorted(errors)
    before = np.array([np.linalg.norm(e) for e in errors.values()])
    after = []
    for i, cloud in enumerate(released):
        walk = np.array([1.0, 0.2, 0.0]) * i / 15.0
        after.append(np.linalg.norm(cloud.points_m.mean(0) - (base.points_m.mean(0) + walk)))
    assert np.sqrt(np.mean(np.square(after))) < 0.5 * np.sqrt(np.mean(np.square(before)))


def test_a_damaged_image_costs_its_window_not_the_run(tmp_path):
    source = tmp_path / "damaged.mcap"
    with RecordingWriter(source) as writer:
        colors = 0
        for raw in ArtifactReader(EXAMPLE).messages(list(RECONSTRUCT.input_topics)):
            data = raw.data
            if raw.topic == topics.COLOR:
                colors += 1
                if colors == 5:
                    data = b'{"timestamp":{"sec":0,"nsec":0},"frame_id":"camera","data":"AAAA","format":"jpeg"}'
            writer.write_raw(raw.topic, schema_name=raw.schema_name, schema_data=raw.schema_data, data=data, log_time_ns=raw.log_time_ns)
    outcome = run_stage(RECONSTRUCT, windows_only(), [source], tmp_path / "r.mcap", cache=CacheStore(tmp_path / "c"))
    windows = _windows(tmp_path / "r.mcap")
    assert len(windows) == colors // 3 and sum(w.skipped for w in windows) == 1
    assert any("skipped" in w and "jpeg" in w for w in outcome.warnings)
