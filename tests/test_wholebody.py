"""The whole-body model in `ppacap reconstruct` and `ppacap eval flight`: written, read back, drawn,
scored, and refused or skipped with a warning where the flight cannot give one."""

from __future__ import annotations

import numpy as np
import pytest
from test_cli import assert_clean_error, run

from conftest import EXAMPLE
from ppacap import topics
from ppacap.artifacts.container import ArtifactReader, RecordingWriter
from ppacap.errors import PpacapError
from ppacap.messages.ppacap import BodyModel

FAST_FIT = ("--body.fit.shape-iterations", "30", "--body.fit.pose-iterations", "20")
"""A shorter fit: these tests check the plumbing, not the fit's accuracy (benchmarks/wholebody.py does)."""


@pytest.fixture(scope="module")
def walk(tmp_path_factory, body):
    """A 3 s circle walk flown by the live loop (so it records detections and a track) and its reconstruction."""
    from ppacap.geometry.camera import CameraPreset
    from ppacap.live.config import FlightParams, SimCameraConfig
    from ppacap.live.flight import run_flight

    directory = tmp_path_factory.mktemp("walk")
    flight, recon = directory / "flight.mcap", directory / "recon.mcap"
    run_flight(FlightParams(camera=SimCameraConfig(duration_s=3.0, scenario="circle"), camera_preset=CameraPreset.D435_424, seed=2), flight)
    result = run("reconstruct", str(flight), "-o", str(recon), "--mesh", str(directory / "body.glb"), *FAST_FIT)
    assert result.returncode == 0, result.stderr
    return flight, recon, directory, result


def _messages(path, topic):
    return [raw.decode() for raw in ArtifactReader(path).messages([topic])]


def test_reconstruct_writes_the_model_its_posed_scenes_and_a_mesh_with_four_views(walk):
    from ppacap.bodyfit.wholebody import read_whole_body

    flight, recon, directory, result = walk
    (model,) = _messages(recon, topics.RECON_BODY_MODEL)
    frames = len(_messages(flight, topics.DEPTH))
    assert isinstance(model, BodyModel) and model.model == "anny" and frames - 2 <= len(model.poses) <= frames
    stamps = [p.stamp_ns for p in model.poses]
    assert stamps == sorted(stamps) and any(p.fitted for p in model.poses) and any(not p.fitted for p in model.poses)
    whole = read_whole_body(recon)
    assert whole is not None and np.isfinite(whole.model.offsets_m).all() and whole.model.seen.any() and not whole.model.seen.all()
    assert np.abs(whole.model.offsets_m).max() <= 0.06 + 1e-9, "the fusion's max_offset_m bounds the offsets"
    windows = _messages(recon, topics.RECON_CLOUD)
    scenes = list(ArtifactReader(recon).messages([topics.RECON_BODY]))
    assert len(scenes) == len(windows) and [s.log_time_ns for s in scenes] == [w.timestamp.to_ns() for w in windows]
    (mesh,) = _messages(recon, topics.RECON_BODY_MESH)
    assert mesh.entities[0].models[0].media_type == "model/gltf-binary" and mesh.entities[0].models[0].data[:4] == b"glTF"
    assert (directory / "body.glb").read_bytes()[:4] == b"glTF" and (directory / "body.png").stat().st_size > 10_000
    assert "wrote the whole-body model" in result.stdout


def test_the_model_reads_back_as_written_and_poses_like_the_fit(walk):
    from ppacap.bodyfit.wholebody import WholeBody, read_whole_body

    whole = read_whole_body(walk[1])
    again = WholeBody.from_message(whole.message())
    assert np.array_equal(again.model.offsets_m, whole.model.offsets_m) and np.array_equal(again.model.colors, whole.model.colors)
    pose = whole.fit.poses[len(whole.fit.poses) // 2]
    (fused,), (plain,) = whole.model.posed_vertices([pose]), whole.plain().model.posed_vertices([pose])
    moved = np.linalg.norm(fused - plain, axis=1)
    assert np.allclose(moved, np.abs(whole.model.offsets_m), atol=1e-9), "the offsets move each vertex along its normal"


def test_a_malformed_model_message_is_a_clear_error(walk):
    from ppacap.bodyfit.wholebody import WholeBody, read_whole_body

    message = read_whole_body(walk[1]).message()
    with pytest.raises(PpacapError, match="offsets, weights and colours"):
        WholeBody.from_message(message.model_copy(update={"vertex_offsets_m": message.vertex_offsets_m[:-1]}))
    with pytest.raises(PpacapError, match="ppacap reads anny"):
        WholeBody.from_message(message.model_copy(update={"model": "smpl"}))


def test_the_windows_do_not_change_with_the_model(walk, tmp_path):
    flight, recon, _, _ = walk
    windows_only = tmp_path / "windows.mcap"
    assert run("reconstruct", str(flight), "-o", str(windows_only), "--body.model", "none").returncode == 0
    assert not _messages(windows_only, topics.RECON_BODY_MODEL)
    for with_body, without in zip(
        ArtifactReader(recon).messages([topics.RECON_CLOUD]), ArtifactReader(windows_only).messages([topics.RECON_CLOUD]), strict=True
    ):
        assert with_body.data == without.data


def test_the_model_is_the_same_for_the_same_flight_and_seed(walk, tmp_path):
    flight, recon, _, _ = walk
    again = tmp_path / "again.mcap"
    assert run("reconstruct", str(flight), "-o", str(again), *FAST_FIT, "--force").returncode == 0
    first, second = (next(ArtifactReader(p).messages([topics.RECON_BODY_MODEL])).data for p in (recon, again))
    assert first == second


def test_eval_flight_scores_the_fit_and_the_fused_model_and_draws_the_distance(walk, tmp_path):
    import csv

    from ppacap.evaluation.plots import png_title

    flight, recon, _, _ = walk
    out = tmp_path / "eval"
    result = run("eval", "flight", str(flight), str(recon), "--every-n", "5", "--body-instants", "3", "-o", str(out))
    assert result.returncode == 0, result.stderr
    rows = list(csv.DictReader((out / "flight_scores.csv").open()))
    by_source = {source: [r for r in rows if r["source"] == source] for source in ("body-fit", "body", "body-seen")}
    assert all(len(chosen) == 3 for chosen in by_source.values()), {k: len(v) for k, v in by_source.items()}
    for row in rows:
        assert 0.0 <= float(row["coverage"]) <= 1.0 and np.isfinite(float(row["chamfer_mm"]))
    body = [float(r["chamfer_mm"]) for r in by_source["body"]]
    assert all(5.0 < cd < 150.0 for cd in body), body
    assert "whole-body model: fused" in result.stdout
    assert "whole-body model" in png_title(out / "flight_body_distance.png")


def test_too_few_usable_frames_is_one_warning_and_the_windows_are_still_written(tmp_path):
    """The shipped example was flown by the follow planner, which records no track: no model, the windows all there."""
    out = tmp_path / "recon.mcap"
    result = run("reconstruct", str(EXAMPLE), "-o", str(out), "--mesh", str(tmp_path / "body.ply"))
    assert result.returncode == 0, result.stderr
    warnings = [line for line in result.stderr.splitlines() if line.startswith("warning")]
    assert len(warnings) == 2 and "no whole-body model" in warnings[0] and topics.ACTOR_TRACK in warnings[0], warnings
    assert "no mesh written" in warnings[1] and not (tmp_path / "body.ply").exists()
    assert len(_messages(out, topics.RECON_CLOUD)) == 10 and not _messages(out, topics.RECON_BODY_MODEL)


def test_a_truncated_flight_builds_its_model_from_every_complete_chunk(walk, tmp_path):
    flight = walk[0]
    data = flight.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    out = tmp_path / "recon.mcap"
    result = run("reconstruct", str(cut), "-o", str(out), *FAST_FIT)
    assert result.returncode == 0, result.stderr
    (model,) = _messages(out, topics.RECON_BODY_MODEL)
    recorded = [raw.log_time_ns for raw in ArtifactReader(cut).messages([topics.DEPTH])]
    assert model.poses and model.poses[-1].stamp_ns <= recorded[-1] and len(model.poses) <= len(recorded)


@pytest.mark.parametrize("name", ["body.obj", "body"])
def test_a_mesh_file_of_another_kind_is_refused_before_any_work(tmp_path, name):
    result = run("reconstruct", str(EXAMPLE), "-o", str(tmp_path / "r.mcap"), "--mesh", str(tmp_path / name))
    assert_clean_error(result, "--mesh writes .ply or .glb files")
    assert not (tmp_path / "r.mcap").exists()


def test_a_recording_with_a_broken_model_message_is_refused_by_eval(walk, tmp_path):
    flight, recon, _, _ = walk
    broken = tmp_path / "broken.mcap"
    with RecordingWriter(broken) as writer:
        for raw in ArtifactReader(recon):
            data = raw.data
            if raw.topic == topics.RECON_BODY_MODEL:
                data = data.replace(b'"vertex_weights":[', b'"vertex_weights":[1.0,', 1)
            writer.write_raw(raw.topic, schema_name=raw.schema_name, schema_data=raw.schema_data, data=data, log_time_ns=raw.log_time_ns)
    result = run("eval", "flight", str(flight), str(broken), "--every-n", "10", "--body-instants", "1", "-o", str(tmp_path / "e"))
    assert_clean_error(result, "offsets, weights and colours")
