"""Simulated flights end to end: topics, rates, Foxglove validity, determinism, the fly command."""

from __future__ import annotations

import gc
import json
from pathlib import Path

import jsonschema
import numpy as np
import pytest
from typer.testing import CliRunner

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.artifacts.info import summarize
from ppacap.cli import app
from ppacap.geometry.transforms import Transform
from ppacap.live.flight import run_flight
from ppacap.messages.images import decode_color, decode_depth
from ppacap.sim.actor import regenerate
from ppacap.sim.render import render

FOXGLOVE = Path(__file__).parent / "data" / "foxglove"


def test_a_flight_records_every_topic_at_its_rate(short_flight):
    path, _params, summary = short_flight
    info = {t.topic: t for t in summarize(path).topics}
    frames = summary.frames
    assert frames == int(1.5 * 15) + 1
    per_frame = (topics.COLOR, topics.DEPTH, topics.MASK, topics.CALIBRATION, topics.TF, topics.DRONE_STATE, topics.ACTOR_TRUTH)
    for topic in per_frame:
        assert info[topic].messages == frames and info[topic].rate_hz == pytest.approx(15.0, rel=1e-6)
    assert info[topics.ACTOR_MESH].messages == 2
    assert summary.actor_in_view == 1.0 and summary.min_distance_m > 3.5


def test_flight_messages_validate_against_foxglove_schemas(short_flight):
    path, _, _ = short_flight
    seen = set()
    for message in ArtifactReader(path):
        if message.schema_name.startswith("foxglove.") and message.topic not in seen:
            seen.add(message.topic)
            schema = json.loads((FOXGLOVE / f"{message.schema_name}.json").read_text())
            jsonschema.validate(json.loads(message.data), schema)
    assert {topics.COLOR, topics.DEPTH, topics.MASK, topics.CALIBRATION, topics.TF, topics.ACTOR_MESH} <= seen
    (mesh,) = [m.decode() for m in ArtifactReader(path).messages([topics.ACTOR_MESH])][:1]
    (triangles,) = mesh.entities[0].triangles
    assert len(triangles.points) == len(triangles.colors) > 1000
    assert len(triangles.indices) % 3 == 0 and max(triangles.indices) < len(triangles.points)


def test_recorded_frames_rerender_from_the_recorded_truth(short_flight, body):
    """ActorTruth and /tf in the file are enough to regenerate the rendered view."""
    path, params, _ = short_flight
    spec = params.camera_preset.spec()
    by_stamp: dict[int, dict] = {}
    for message in ArtifactReader(path).messages([topics.TF, topics.ACTOR_TRUTH, topics.MASK, topics.DEPTH, topics.COLOR]):
        by_stamp.setdefault(message.log_time_ns, {})[message.topic] = message.decode()
    normalized = []
    for stamp in sorted(by_stamp)[10:20]:  # correlated noise: one frame's actor holds only a few dozen independent samples
        record = by_stamp[stamp]
        frames = {(t.parent_frame_id, t.child_frame_id): Transform.from_message(t) for t in record[topics.TF].transforms}
        world_from_camera = (frames[("world", "drone")] @ frames[("drone", "camera")]).matrix
        vertices, triangles = regenerate(record[topics.ACTOR_TRUTH])
        view = render(spec, world_from_camera, vertices, triangles, body.vertex_colors)
        mask = decode_color(record[topics.MASK])[..., 0] > 127
        overlap = (mask & view.mask).sum() / (mask | view.mask).sum()
        assert overlap > 0.995
        depth = decode_depth(record[topics.DEPTH])
        both = view.mask & mask & np.isfinite(depth)
        normalized.append((depth[both] - view.depth_m[both]) / spec.noise.sigma_m(view.depth_m[both], spec.focal_px))
    errors = np.concatenate(normalized)
    assert errors.std() == pytest.approx(1.0, rel=0.1), "recorded depth = rendered depth + the stereo noise model"
    assert abs(np.median(errors)) < 0.1


def test_the_same_seed_gives_the_same_file(tmp_path, short_flight):
    path, params, _ = short_flight
    again = run_flight(params, tmp_path / "again.mcap").path
    assert again.read_bytes() == path.read_bytes()
    other = run_flight(params.model_copy(update={"seed": 5}), tmp_path / "other.mcap").path
    assert other.read_bytes() != path.read_bytes()


def test_start_up_objects_stay_out_of_full_garbage_collections_while_flying(tmp_path, short_flight):
    """A full collection over what start-up made (modules, models) paused the loop's thread for
    0.4 to 1 s; during a flight those objects are frozen out of it, and released after it."""
    _, params, _ = short_flight
    before = len(gc.get_objects())
    frozen: list[int] = []
    run_flight(params, tmp_path / "flight.mcap", on_progress=lambda progress: frozen.append(gc.get_freeze_count()))
    assert frozen and min(frozen) > before / 2
    assert gc.get_freeze_count() == 0


def test_fly_command_writes_a_flight_and_refuses_bad_options(tmp_path, body):
    out = tmp_path / "cli.mcap"
    result = CliRunner().invoke(
        app, ["fly", "--duration", "0.5", "--camera-preset", "d435-424x240", "--scenario", "stop-and-turn", "-o", str(out)]
    )
    assert result.exit_code == 0, result.output
    assert "wrote" in result.output and "actor in view in 100% of frames" in result.output
    assert summarize(out).messages > 0
    bad = CliRunner().invoke(app, ["fly", "--duration", "-1", "-o", str(out)])
    assert bad.exit_code == 2 and "--duration" in bad.output


class FakeClock:
    """Stands in for the simulator's ``time`` module: time passes only by sleeping, plus 1 ms of
    work per reading, so pacing is checked without depending on how fast this machine is."""

    def __init__(self) -> None:
        self.now_s = 1000.0
        self.slept_s: list[float] = []

    def perf_counter(self) -> float:
        self.now_s += 1e-3
        return self.now_s

    def sleep(self, seconds: float) -> None:
        self.slept_s.append(seconds)
        self.now_s += seconds


def test_realtime_paces_frames_to_the_wall_clock(monkeypatch, short_flight):
    """Paced, frame i is delivered i / rate_hz after the first (and not later than the work it took)."""
    import ppacap.sim.world

    _, params, _ = short_flight
    clock = FakeClock()
    monkeypatch.setattr(ppacap.sim.world, "time", clock)
    delivered_s: list[float] = []
    camera = params.camera.model_copy(update={"duration_s": 0.5}).open(params, realtime=True)
    while camera.index + 1 < camera.frame_count:
        camera.wait(1.0)
        delivered_s.append(clock.now_s)
    assert len(delivered_s) == camera.frame_count == 8
    schedule_s = delivered_s[0] + np.arange(len(delivered_s)) / camera.rate_hz
    assert np.all(np.array(delivered_s) >= schedule_s - 1e-3) and np.all(np.array(delivered_s) <= schedule_s + 3e-3)


def test_fly_realtime_option_paces_the_simulator(monkeypatch, tmp_path, body):
    """``ppacap fly --realtime`` paces the simulator; without it the simulator never waits."""
    import ppacap.sim.world

    clock = FakeClock()
    monkeypatch.setattr(ppacap.sim.world, "time", clock)
    args = ["fly", "--duration", "0.4", "--camera-preset", "d435-424x240", "--planner", "follow", "--mesh-rate-hz", "0"]
    assert CliRunner().invoke(app, [*args, "-o", str(tmp_path / "fast.mcap")]).exit_code == 0
    assert clock.slept_s == []
    assert CliRunner().invoke(app, [*args, "--realtime", "-o", str(tmp_path / "paced.mcap")]).exit_code == 0
    assert sum(clock.slept_s) > 0.3
