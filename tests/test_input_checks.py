"""Every command checks its inputs and outputs before its long work: a wrong input is one line
``error: ...``, exit 2, with nothing written and the work never started (spied on, not timed)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_cli import assert_clean_error, run

from conftest import EXAMPLE, write_small
from ppacap import topics
from ppacap.artifacts.container import ArtifactReader, RecordingWriter
from ppacap.messages.foxglove import Log, Time
from ppacap.messages.pointcloud import cloud_message
from ppacap.messages.ppacap import BoundingBox, Detection, Keypoint2D
from ppacap.pipeline.checks import TOPICS, MissingDirs, OutputKind, check_output
from ppacap.stages import STAGES


class Spy:
    """Stands in for a command's expensive function and records whether it was reached."""

    def __init__(self) -> None:
        self.calls = 0

    def __call__(self, *args, **kwargs):
        self.calls += 1
        raise AssertionError("the expensive work started before the inputs were checked")


@pytest.fixture
def spy(monkeypatch):
    """Spies on the expensive work of every command: reading a stage's inputs, scoring, flying, training."""
    import ppacap.evaluation.experiments
    import ppacap.evaluation.flights
    import ppacap.evaluation.scoring
    import ppacap.live.flight
    import ppacap.perception.heading
    import ppacap.pipeline.runner

    spy = Spy()
    for module, name in [
        (ppacap.pipeline.runner, "merged"),
        (ppacap.evaluation.scoring.TruthScorer, "from_flight"),
        (ppacap.evaluation.scoring, "score_frames"),
        (ppacap.evaluation.scoring, "evaluate_tracking"),
        (ppacap.evaluation.experiments, "correlation_rows"),
        (ppacap.evaluation.experiments, "run_cells"),
        (ppacap.evaluation.flights, "run_study"),
        (ppacap.live.flight, "partial_file"),
        (ppacap.perception.heading, "train_heading"),
    ]:
        monkeypatch.setattr(module, name, spy)
    return spy


def detections(path: Path) -> Path:
    """What `ppacap detect` writes, without the flight it read."""
    box = BoundingBox(x_min_px=10, y_min_px=10, x_max_px=50, y_max_px=90)
    with RecordingWriter(path) as writer:
        detection = Detection(stamp_ns=1, frame_id="camera", bbox=box, score=1.0, keypoints=[Keypoint2D()] * 17, backend="truth")
        writer.write(topics.DETECTION, detection)
    return path


def reconstruction(path: Path) -> Path:
    """What `ppacap reconstruct` writes: fused windows on /recon/cloud."""
    with RecordingWriter(path) as writer:
        writer.write(topics.RECON_CLOUD, cloud_message(np.zeros((4, 3)), np.zeros((4, 3)), stamp_ns=1))
    return path


def wrong_schema(path: Path, topic: str) -> Path:
    """The example flight with ``topic`` carrying foxglove.Log, a schema ppacap writes elsewhere."""
    with RecordingWriter(path) as writer:
        for raw in ArtifactReader(EXAMPLE):
            if raw.topic != topic:
                writer.copy(raw)
        writer.write(topic, Log(timestamp=Time.from_ns(1), message="not a calibration"))
    return path


def wrong_inputs(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    """Each class of wrong input: the file, and what its error says about it."""
    missing = tmp_path / "missing.mcap"
    junk = tmp_path / "notes.csv"
    junk.write_text("a,b\n1,2\n")
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    logs = tmp_path / "logs.mcap"
    with RecordingWriter(logs) as writer:
        writer.write(topics.LOG, Log(timestamp=Time.from_ns(1), message="only a log"))
    return {
        "missing file": (missing, f"{missing}: no such file"),
        "not MCAP": (junk, f"{junk}: not an MCAP file"),
        "empty file": (empty, f"{empty}: not an MCAP file (it is empty)"),
        "missing topic": (logs, "no messages on"),
    }


WRONG = ["missing file", "not MCAP", "empty file", "missing topic"]


def assert_nothing_written(tmp_path: Path, spy: Spy, before: set[Path]) -> None:
    assert spy.calls == 0
    assert set(tmp_path.rglob("*")) == before, "a failed command left files behind"


@pytest.mark.parametrize(
    ("stage", "kind"),
    [(stage, kind) for stage in sorted(STAGES) for kind in WRONG if (stage, kind) != ("trim", "missing topic")],  # trim takes any topic
)
def test_every_stage_command_refuses_a_wrong_input_before_reading_it(tmp_path, spy, stage, kind):
    path, fragment = wrong_inputs(tmp_path)[kind]
    before = set(tmp_path.rglob("*"))
    assert_clean_error(run(stage, str(path), "-o", str(tmp_path / "out.mcap")), fragment)
    assert_nothing_written(tmp_path, spy, before)


@pytest.mark.parametrize("kind", WRONG)
@pytest.mark.parametrize("position", ["flight", "reconstruction"])
def test_eval_flight_refuses_a_wrong_input_before_scoring(tmp_path, spy, kind, position):
    path, fragment = wrong_inputs(tmp_path)[kind]
    recon = reconstruction(tmp_path / "recon.mcap")
    args = [str(path), str(recon)] if position == "flight" else [str(EXAMPLE), str(path)]
    before = set(tmp_path.rglob("*"))
    assert_clean_error(run("eval", "flight", *args, "-o", str(tmp_path / "eval")), fragment)
    assert_nothing_written(tmp_path, spy, before)


def test_a_flight_given_as_the_reconstruction_is_named_at_once(tmp_path, spy):
    """The new user's `ppacap eval flight flight.mcap flight.mcap`: refused before 90 s of scoring views."""
    result = run("eval", "flight", str(EXAMPLE), str(EXAMPLE), "-o", str(tmp_path / "eval"))
    assert_clean_error(
        result,
        f"{EXAMPLE}, the reconstruction: no messages on /recon/cloud; it holds a flight recording (`ppacap fly`), not a reconstruction",
    )
    assert spy.calls == 0 and not (tmp_path / "eval").exists()


def test_a_reconstruction_given_as_the_flight_is_named(tmp_path, spy):
    recon = reconstruction(tmp_path / "recon.mcap")
    result = run("eval", "flight", str(recon), "-o", str(tmp_path / "eval"))
    assert_clean_error(result, f"{recon}, the flight: no messages on /actor/truth, /camera/depth")
    assert "it holds a reconstruction (`ppacap reconstruct`)" in result.stderr
    assert spy.calls == 0
    result = run("reconstruct", str(recon), "-o", str(tmp_path / "again.mcap"))
    assert_clean_error(result, f"in {recon}, which holds a reconstruction (`ppacap reconstruct`): add a flight recording")
    assert spy.calls == 0 and not (tmp_path / "again.mcap").exists()


def test_localize_without_the_flight_says_to_add_it(tmp_path, spy):
    det = detections(tmp_path / "det.mcap")
    result = run("localize", str(det), "-o", str(tmp_path / "obs.mcap"))
    assert_clean_error(
        result,
        f"stage localize: no messages on /camera/calibration, /tf in {det}, which holds the output of `ppacap detect`: "
        "add a flight recording (`ppacap fly`) to the inputs",
    )
    assert spy.calls == 0 and not (tmp_path / "obs.mcap").exists()


def test_localize_without_the_detections_says_to_add_them(tmp_path, spy):
    result = run("localize", str(EXAMPLE), "-o", str(tmp_path / "obs.mcap"))
    assert_clean_error(result, "no messages on /actor/detection")
    assert "add the output of `ppacap detect` to the inputs" in result.stderr
    assert spy.calls == 0


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["plan"], "no messages on /actor/track"),
        (["plan", "--actor", "truth", "--planner", "ppa-observed"], "no messages on /actor/detection"),
        (["detect", "--backend", "onnx", "--model", "m.onnx"], "no messages on /camera/color"),
        (["detect", "--backend", "pose"], "no messages on /camera/color"),
    ],
)
def test_what_a_stage_needs_follows_its_params(tmp_path, spy, args, fragment):
    source = tmp_path / "logs.mcap"
    write_small(source)
    inputs = [str(EXAMPLE)] if args[0] == "plan" else [str(source)]
    assert_clean_error(run(args[0], *inputs, *args[1:], "-o", str(tmp_path / "out.mcap")), fragment)
    assert spy.calls == 0


@pytest.mark.parametrize("command", [["reconstruct"], ["eval", "flight"]])
def test_a_topic_with_the_wrong_schema_is_refused(tmp_path, spy, command):
    flight = wrong_schema(tmp_path / "flight.mcap", topics.CALIBRATION)
    out = tmp_path / ("out.mcap" if command == ["reconstruct"] else "eval")
    result = run(*command, str(flight), "-o", str(out))
    assert_clean_error(result, f"{flight}: topic /camera/calibration carries foxglove.Log, expected foxglove.CameraCalibration")
    assert spy.calls == 0 and not out.exists()


def test_a_pipeline_with_a_wrong_input_fails_before_any_stage_runs(tmp_path, spy):
    (tmp_path / "flight.mcap").write_bytes(EXAMPLE.read_bytes())
    detections(tmp_path / "det.mcap")
    (tmp_path / "p.toml").write_text(
        "[stages.trail]\nstage = 'drone-path'\ninputs = ['flight.mcap']\noutput = 'out/trail.mcap'\n"
        "[stages.observations]\nstage = 'localize'\ninputs = ['det.mcap']\noutput = 'out/obs.mcap'\n"
    )
    assert_clean_error(run("run", str(tmp_path / "p.toml")), "stage 'observations': stage localize: no messages on /camera/calibration")
    assert spy.calls == 0 and not (tmp_path / "out").exists()


def test_a_pipeline_stage_may_need_what_an_earlier_stage_writes(tmp_path):
    (tmp_path / "flight.mcap").write_bytes(EXAMPLE.read_bytes())
    (tmp_path / "p.toml").write_text(
        "[stages.observations]\nstage = 'localize'\ninputs = ['flight.mcap', 'out/det.mcap']\noutput = 'out/obs.mcap'\n"
        "[stages.detections]\nstage = 'detect'\ninputs = ['flight.mcap']\noutput = 'out/det.mcap'\n"
    )
    result = run("run", str(tmp_path / "p.toml"))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "out" / "obs.mcap").exists()


@pytest.mark.parametrize(
    "command",
    [
        ["trim", str(EXAMPLE)],
        ["reconstruct", str(EXAMPLE)],
        ["fly", "--duration", "0.1"],
        ["train-heading"],
    ],
)
def test_a_missing_output_directory_is_an_error_without_mkdir(tmp_path, spy, command):
    out = tmp_path / "no" / "such" / "out.mcap"
    assert_clean_error(
        run(*command, "-o", str(out)), f"{tmp_path / 'no' / 'such'}: no such directory for {out} (create it, or pass --mkdir)"
    )
    assert spy.calls == 0 and not (tmp_path / "no").exists()


@pytest.mark.parametrize(
    "command",
    [
        ["eval", "flight", str(EXAMPLE)],
        ["eval", "correlation"],
        ["eval", "planners"],
        ["eval", "tracking"],
        ["eval", "flights"],
    ],
)
def test_an_eval_output_directory_is_checked_before_the_evaluation(tmp_path, spy, command):
    out = tmp_path / "no" / "such" / "eval"
    assert_clean_error(run(*command, "-o", str(out)), f"{tmp_path / 'no' / 'such'}: no such directory for {out}")
    assert spy.calls == 0 and not (tmp_path / "no").exists()
    afile = tmp_path / "afile"
    afile.write_text("")
    assert_clean_error(run(*command, "-o", str(afile)), f"{afile}: is a file, not an output directory")
    assert spy.calls == 0


def test_mkdir_creates_the_output_directory(tmp_path):
    out = tmp_path / "new" / "dir" / "trail.mcap"
    result = run("drone-path", str(EXAMPLE), "-o", str(out), "--mkdir")
    assert result.returncode == 0, result.stderr
    assert out.exists()


def test_check_output_creates_nothing_and_refuses_what_cannot_be_written(tmp_path):
    nested = tmp_path / "a" / "b" / "out.mcap"
    assert check_output(nested, dirs=MissingDirs.CREATE) == nested
    assert not (tmp_path / "a").exists(), "the writer creates the directories, once the work is done"
    blocker = tmp_path / "blocker"
    blocker.write_text("")
    with pytest.raises(Exception, match="is not a directory"):
        check_output(blocker / "out.mcap", dirs=MissingDirs.CREATE)
    with pytest.raises(Exception, match="is a directory, not an output file"):
        check_output(tmp_path)
    assert check_output(tmp_path, kind=OutputKind.DIRECTORY) == tmp_path


def test_info_summarizes_every_readable_file_then_names_the_unreadable(tmp_path):
    good = tmp_path / "a.mcap"
    write_small(good)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    junk = tmp_path / "notes.csv"
    junk.write_text("a,b\n")
    result = run("info", str(good), str(EXAMPLE), str(empty), str(junk))
    assert_clean_error(
        result,
        f"2 of 4 files unreadable: {empty}: not an MCAP file (it is empty); {junk}: not an MCAP file (bad magic bytes)",
    )
    assert f"{good}: " in result.stdout and f"{EXAMPLE}: 221 messages" in result.stdout
    assert "recovered from truncation" not in result.stdout


def test_the_topic_table_agrees_with_what_the_stages_write():
    """A stage's output topics carry the schema the table lists, and the table names the stage as their source."""
    for stage in STAGES.values():
        for topic, schema in (stage.output_topics or {}).items():
            assert schema in TOPICS[topic].schemas, (stage.name, topic)
            if stage.name != "heading":  # heading refines localize's observations
                assert f"`ppacap {stage.name}`" in TOPICS[topic].source, (stage.name, topic)
    for name, value in vars(topics).items():
        if name.isupper() and isinstance(value, str):
            assert value in TOPICS, f"topics.{name} has no entry in the table of inputs"


def test_a_file_s_topics_come_from_its_summary_and_from_a_linear_read_alike(tmp_path):
    path = tmp_path / "rec.mcap"
    write_small(path, seconds=3.0)
    whole = ArtifactReader(path).topics()
    assert {t: (i.schema_names, i.messages) for t, i in whole.items()} == {
        "/actor/observation": (("ppacap.ActorObservation",), 45),
        "/log": (("foxglove.Log",), 9),
    }
    blob = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(blob[: len(blob) - 30])  # footer gone: read linearly
    assert ArtifactReader(cut).topics() == whole


def failing_camera(params, *, after_frames: int):
    """The simulator's camera, failing (as a real one can) once ``after_frames`` frames were delivered."""
    from ppacap.errors import PpacapError
    from ppacap.sim.world import SimCamera

    class Failing(SimCamera):
        def wait(self, timeout_s):
            if self.index + 1 >= after_frames:
                raise PpacapError("the camera stopped")
            return super().wait(timeout_s)

    sim = params.camera
    return Failing(params.camera_preset.spec(), scenario=sim.scenario, duration_s=sim.duration_s, speed_mps=sim.speed_mps,
                   shape=sim.body.shape(), detail=sim.body.detail(seed=params.seed), seed=params.seed, mesh_rate_hz=0.0)  # fmt: skip


def short_params():
    from ppacap.geometry.camera import CameraPreset
    from ppacap.live.config import FlightParams, FlyPlanner, LivePlanParams, SimCameraConfig

    return FlightParams(
        camera=SimCameraConfig(duration_s=1.0, mesh_rate_hz=0.0), camera_preset=CameraPreset.D435_424,
        plan=LivePlanParams(planner=FlyPlanner.FOLLOW),
    )  # fmt: skip


def test_a_flight_that_fails_before_its_first_frame_leaves_no_file_and_an_older_one_untouched(tmp_path, body):
    from ppacap.errors import PpacapError
    from ppacap.live.flight import run_flight

    out = tmp_path / "flight.mcap"
    out.write_bytes(EXAMPLE.read_bytes())
    params = short_params()
    with pytest.raises(PpacapError, match="the camera stopped"):
        run_flight(params, out, camera=failing_camera(params, after_frames=0))
    assert out.read_bytes() == EXAMPLE.read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight.mcap"], "the temporary recording was left behind"


def test_a_flight_that_fails_after_frames_keeps_its_recording_closed(tmp_path, body):
    from ppacap.errors import PpacapError
    from ppacap.live.flight import run_flight

    out = tmp_path / "flight.mcap"
    params = short_params()
    with pytest.raises(PpacapError, match="the camera stopped"):
        run_flight(params, out, camera=failing_camera(params, after_frames=3))
    reader = ArtifactReader(out)
    states = list(reader.messages([topics.DRONE_STATE]))
    assert len(states) == 3 and reader.report.complete, "the recording of the frames flown was lost or left unclosed"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["flight.mcap"]


def test_fly_without_a_vehicle_leaves_no_recording(tmp_path):
    from test_mavlink import free_port

    out = tmp_path / "mav.mcap"
    result = run("fly", "--drone", "mavlink", "--connect", f"udpin:127.0.0.1:{free_port()}", "--heartbeat-timeout-s", "0.5", "-o", str(out))
    assert_clean_error(result, "no heartbeat from a vehicle")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("missing", ["--detector-model", "--realsense-bag"])
def test_fly_refuses_a_missing_input_file_before_contacting_the_vehicle(tmp_path, spy, missing):
    model, bag = tmp_path / "pose.onnx", tmp_path / "walk.bag"
    for path in (model, bag):
        path.write_bytes(b"present")
    gone = model if missing == "--detector-model" else bag
    gone.unlink()
    result = run(
        "fly", "--drone", "mavlink", "--camera", "realsense", "--realsense-bag", str(bag), "--detector", "onnx",
        "--detector-model", str(model), "-o", str(tmp_path / "flight.mcap"),
    )  # fmt: skip
    assert_clean_error(result, f"{gone}: no such file ({missing})")
    assert spy.calls == 0 and not (tmp_path / "flight.mcap").exists()
