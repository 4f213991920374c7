"""The command line: help for every command, stage commands with caching, pipelines, clean errors."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
from typer.testing import CliRunner

from conftest import EXAMPLE, REPO, write_small
from ppacap.artifacts.container import RecordingWriter
from ppacap.cli import app

COMMANDS = [
    "fly", "detect", "localize", "heading", "track", "plan", "run", "reconstruct", "eval", "eval flight", "eval flights",
    "info", "train-heading", "trim", "drone-path", "view",
]  # fmt: skip


@dataclass
class Outcome:
    returncode: int
    stdout: str
    stderr: str


def ppacap(*args: str) -> Outcome:
    """Run the real command in a child process, as a user would: what libraries print on import
    or from native code reaches its stderr too."""
    result = subprocess.run([sys.executable, "-m", "ppacap", *args], check=False, capture_output=True, text=True)
    return Outcome(result.returncode, result.stdout, result.stderr)


def run(*args: str) -> Outcome:
    """Run the command in this process (the same entry point, a second faster); an exception that
    escaped the command layer fails the test here."""
    result = CliRunner().invoke(app, list(args))
    if result.exception is not None and not isinstance(result.exception, SystemExit):
        raise AssertionError(f"ppacap {' '.join(args)} raised {result.exception!r}") from result.exception
    return Outcome(result.exit_code, result.stdout, result.stderr)


def invoke(*args: str):
    return CliRunner().invoke(app, list(args))


def assert_clean_error(result: Outcome, fragment: str) -> None:
    assert result.returncode == 2, result.stderr
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and fragment in lines[0], result.stderr
    assert "Traceback" not in result.stderr + result.stdout


@pytest.mark.parametrize("command", COMMANDS)
def test_every_command_has_help(command):
    result = invoke(*command.split(), "--help")
    assert result.exit_code == 0, result.output
    assert "Usage" in result.output and len(result.output.splitlines()) > 4


HEAVY = ("torch", "anny", "warp", "roma", "open3d", "numba", "scipy", "filterpy", "cv2", "onnxruntime", "pymavlink", "pyrealsense2",
         "dask", "distributed", "matplotlib", "rich", "rerun", "pyarrow")  # fmt: skip
"""Libraries that take a noticeable part of a second (or seconds) to import: loaded by the code that uses them."""
_LOADED_AFTER_MAIN = (
    "import sys\nfrom ppacap.cli import main\ntry:\n    main()\nfinally:\n"
    f"    print('loaded:', sorted({{name.split('.')[0] for name in sys.modules}} & {set(HEAVY)!r}), file=sys.stderr)"
)


@pytest.mark.parametrize(
    "args", [("--help",), ("fly", "--help"), ("eval", "flights", "--help"), ("reconstruct", "--help"), ("view", "--help")]
)
def test_help_starts_without_the_heavy_libraries(args):
    """Help comes in a fraction of a second because building the command line imports none of them
    (benchmarks/cli_startup.py times it)."""
    result = subprocess.run([sys.executable, "-c", _LOADED_AFTER_MAIN, *args], check=False, capture_output=True, text=True)
    assert result.returncode == 0 and "Usage" in result.stdout, result.stderr
    assert "loaded: []" in result.stderr.splitlines()


def test_top_level_help_lists_every_command():
    result = invoke()
    assert result.exit_code == 0
    for command in (c for c in COMMANDS if " " not in c):
        assert command in result.output


def test_stage_help_comes_from_the_params_model():
    output = invoke("drone-path", "--help").output
    assert "--rate-hz" in output and "Publish the trail at most this often" in output


def test_stage_command_caches_and_explains(tmp_path):
    out = tmp_path / "trail.mcap"
    first = invoke("drone-path", str(EXAMPLE), "-o", str(out), "--rate-hz", "1")
    assert first.exit_code == 0 and "ran: no previous run" in first.output
    second = invoke("drone-path", str(EXAMPLE), "-o", str(out), "--rate-hz", "1")
    assert "didn't change, skipping" in second.output
    changed = invoke("drone-path", str(EXAMPLE), "-o", str(out), "--rate-hz", "2")
    assert "param rate_hz changed (1.0 -> 2.0)" in changed.output
    forced = invoke("drone-path", str(EXAMPLE), "-o", str(out), "--rate-hz", "2", "--force")
    assert "ran: forced" in forced.output


def test_not_mcap_missing_and_bad_option_are_one_line_errors(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all")
    assert_clean_error(ppacap("info", str(junk)), f"{junk}: not an MCAP file")
    assert_clean_error(run("info", str(tmp_path / "missing.mcap")), "no such file")
    assert_clean_error(run("info", "--bogus"), "No such option")
    assert_clean_error(run("trim", str(EXAMPLE), "-o", str(tmp_path / "t.mcap"), "--end-s", "-1"), "--end-s")


def test_unwritable_outputs_are_one_line_errors(tmp_path):
    assert_clean_error(run("trim", str(EXAMPLE), "-o", str(tmp_path)), f"{tmp_path}: is a directory")
    assert_clean_error(ppacap("fly", "--duration", "0.1", "--out", str(tmp_path)), f"{tmp_path}: is a directory")


def test_a_first_flight_on_a_fresh_machine_hears_about_the_body_cache_once_its_output_is_open(tmp_path, monkeypatch, body):
    """Building anny's cache takes minutes, so fly says so; but not before a bad --out is refused."""
    import ppacap.live.flight

    monkeypatch.setattr(ppacap.live.flight, "anny_cache_ready", lambda: False)
    assert_clean_error(run("fly", "--duration", "0.1", "--out", str(tmp_path)), f"{tmp_path}: is a directory")
    flight = run("fly", "--duration", "0.1", "--planner", "follow", "--camera-preset", "d435-424x240", "-o", str(tmp_path / "f.mcap"))
    assert flight.returncode == 0 and "building its cache" in flight.stderr


def test_fly_reports_its_start_up_before_the_first_frame_and_apart_from_the_flight(tmp_path, body, short_flight):
    """Loading torch, anny and the loop's models takes seconds: fly says so before its first
    frame, and its summary does not hide them in the flight's time."""
    flight = run("fly", "--duration", "0.2", "--planner", "follow", "--camera-preset", "d435-424x240", "-o", str(tmp_path / "f.mcap"))
    assert flight.returncode == 0, flight.stderr
    assert any(re.fullmatch(r"start-up [\d.]+ s \(simulator [\d.]+ s\)", line) for line in flight.stderr.splitlines()), flight.stderr
    assert re.search(r"s of flight in [\d.]+ s \([\d.]+x real time\) after [\d.]+ s of start-up", flight.stdout), flight.stdout

    from ppacap.live.flight import run_flight

    _, params, _ = short_flight
    events: list[str] = []
    summary = run_flight(
        params, tmp_path / "g.mcap", on_notice=lambda text: events.append(text), on_progress=lambda progress: events.append("frame")
    )
    first_frame = events.index("frame")
    assert any(event.startswith("start-up ") for event in events[:first_frame]), events[: first_frame + 1]
    assert summary.startup_s > 0.0 and summary.wall_s > 0.0


def test_info_reports_a_recovered_truncated_file(tmp_path):
    path = tmp_path / "rec.mcap"
    write_small(path, seconds=5.0)
    blob = path.read_bytes()
    path.write_bytes(blob[: len(blob) * 2 // 3])
    result = run("info", str(path))
    assert result.returncode == 0, result.stderr
    assert "recovered from truncation" in result.stdout


def test_nan_in_an_input_is_a_clean_error_and_the_input_is_untouched(tmp_path):
    source = tmp_path / "nan.mcap"
    state = b'{"stamp_ns": 1, "pose": {"position": {"x": NaN, "y": 0, "z": 1}, "orientation": {"w": 1}}}'
    with RecordingWriter(source) as writer:
        writer.write_raw("/drone/state", schema_name="ppacap.DroneState", schema_data=b"{}", data=state, log_time_ns=1)
    before = source.read_bytes()
    result = run("drone-path", str(source), "-o", str(tmp_path / "out.mcap"))
    assert_clean_error(result, "not a valid ppacap.DroneState")
    assert source.read_bytes() == before
    assert not (tmp_path / "out.mcap").exists()


def test_missing_topic_is_a_clean_error(tmp_path):
    source = tmp_path / "rec.mcap"
    write_small(source)
    assert_clean_error(run("drone-path", str(source), "-o", str(tmp_path / "o.mcap")), "no messages on /drone/state")


def example_layout(tmp_path: Path) -> Path:
    """A copy of the repository's example pipeline and data, so runs do not touch the checkout."""
    (tmp_path / "stages").mkdir()
    (tmp_path / "examples" / "data").mkdir(parents=True)
    shutil.copy(REPO / "stages" / "example.toml", tmp_path / "stages")
    shutil.copy(EXAMPLE, tmp_path / "examples" / "data")
    return tmp_path / "stages" / "example.toml"


def test_example_pipeline_runs_then_skips_then_reruns_what_changed(tmp_path):
    pipeline = example_layout(tmp_path)
    first = run("run", str(pipeline))
    assert first.returncode == 0, first.stderr
    assert first.stdout.count(" ran: ") == 2
    second = run("run", str(pipeline))
    assert second.stdout.count("didn't change, skipping") == 2
    pipeline.write_text(pipeline.read_text().replace("end_s = 1.0", "end_s = 0.5"))
    third = run("run", str(pipeline)).stdout.splitlines()
    assert "ran: param end_s changed (1.0 -> 0.5)" in third[0]
    assert "ran: input" in third[1] and "modified" in third[1]
    assert (tmp_path / "build" / "example" / "drone_trail.mcap").exists()


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("[stages.a]\nstage = 'nope'\ninputs = ['x.mcap']\noutput = 'y.mcap'\n", "unknown stage 'nope'"),
        (("[stages.a]\nstage = 'trim'\ninputs = ['b.mcap']\noutput = 'a.mcap'\n"
         "[stages.b]\nstage = 'trim'\ninputs = ['a.mcap']\noutput = 'b.mcap'\n"), "cycle"),
        ("[stages.a]\nstage = 'trim'\ninputs = ['missing.mcap']\noutput = 'a.mcap'\n", "does not exist"),
        ("[stages.a]\nstage = 'trim'\ninputs = ['x.mcap']\noutput = 'a.mcap'\nparams = { end_s = 'soon' }\n", "end_s"),
        ("[stages.a]\nstage = 'trim'\ninputs = ['x.mcap']\noutput = 'a.mcap'\nparams = { speed = 1 }\n", "speed"),
        ("[stages.a\n", "not valid TOML"),
    ],
)  # fmt: skip
def test_pipeline_mistakes_are_one_line_errors(tmp_path, text, fragment):
    (tmp_path / "x.mcap").write_bytes(EXAMPLE.read_bytes())
    (tmp_path / "p.toml").write_text(text)
    assert_clean_error(run("run", str(tmp_path / "p.toml")), fragment)
