"""The README, the conventions page and the example files cannot drift from the code."""

from __future__ import annotations

import doctest
import json
import math
import re
import shlex

import numpy as np
from scipy.spatial import cKDTree
from typer.testing import CliRunner

from conftest import EXAMPLE, REPO
from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.artifacts.info import summarize
from ppacap.cli import app
from ppacap.messages import MESSAGE_TYPES
from ppacap.messages.images import decode_color, decode_depth


def quick_start() -> list[str]:
    text = (REPO / "README.md").read_text()
    block = re.search(r"## Quick start\s+```bash\n(.*?)```", text, re.DOTALL)
    assert block, "README has a Quick start with one bash block"
    return [line for line in block.group(1).splitlines() if line.strip()]


def quick_start_commands() -> tuple[str, str, str]:
    """The quick start's two commands, the first split into its install and main parts."""
    first, test = quick_start()
    install, main = first.split(" && ")
    return install, main, test


def test_quick_start_is_install_and_run_then_test():
    install, main, test = quick_start_commands()
    assert install.startswith("pip install ")
    assert main.startswith("ppacap ")
    assert test.startswith("pytest")


def test_ci_runs_the_readme_install_static_checks_and_test_commands():
    install, _, test = quick_start_commands()
    ci_lines = [line.strip() for line in (REPO / ".ci" / "run").read_text().splitlines()]
    checks = ["ruff check .", "ruff format --check .", "mypy"]
    assert all(line in ci_lines for line in [install, *checks, test]), ci_lines
    assert ci_lines.index(install) < min(ci_lines.index(check) for check in checks) and ci_lines.index(checks[-1]) < ci_lines.index(test)


def test_quick_start_main_command_runs(monkeypatch, tmp_path, body):
    _, main, _ = quick_start_commands()
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(app, shlex.split(main)[1:])
    assert result.exit_code == 0, result.output
    assert "wrote flight.mcap" in result.output
    assert {t.topic for t in summarize(tmp_path / "flight.mcap").topics} >= {topics.COLOR, topics.DEPTH, topics.ACTOR_TRUTH}


def test_conventions_examples_hold():
    failures, tried = doctest.testfile(str(REPO / "docs" / "conventions.md"), module_relative=False)
    assert tried > 5 and failures == 0


def test_conventions_topic_table_matches_the_code():
    text = (REPO / "docs" / "conventions.md").read_text()
    rows = dict(re.findall(r"^\| `(/[^`]+)` \| (\S+) \|", text, re.MULTILINE))
    declared = {getattr(topics, name): name for name in dir(topics) if name.isupper()}
    assert set(rows) == set(declared)
    assert all(schema in MESSAGE_TYPES for schema in rows.values())


FLOAT_TOLERANCE = 1e-9
"""Relative and absolute tolerance for regenerated floats (metres, radians, pose parameters).

A regenerated flight differs from the committed one by rounding alone: sums and products that
numpy, torch and the BLAS order differently on other CPUs and builds. Seen: 6.7e-16 m in
position, 1.9e-14 in pose parameters; 1e-9 leaves five orders of magnitude for longer chains of
rounding and is still a nanometre, far below anything the simulation or a stage resolves."""


def assert_close(new, old, where: str = "") -> None:
    """Equal structure and exact ints, strings and bytes; floats equal within FLOAT_TOLERANCE."""
    if isinstance(old, float) or isinstance(new, float):
        assert isinstance(new, (int, float)) and isinstance(old, (int, float)), where
        same = math.isnan(new) and math.isnan(old) or math.isclose(new, old, rel_tol=FLOAT_TOLERANCE, abs_tol=FLOAT_TOLERANCE)
        assert same, f"{where}: {new!r} != {old!r}"
    elif isinstance(old, dict):
        assert isinstance(new, dict) and new.keys() == old.keys(), where
        for key in old:
            assert_close(new[key], old[key], f"{where}.{key}")
    elif isinstance(old, list | tuple):
        assert isinstance(new, list | tuple) and len(new) == len(old), where
        for i, (a, b) in enumerate(zip(new, old, strict=True)):
            assert_close(a, b, f"{where}[{i}]")
    else:
        assert new == old, f"{where}: {new!r} != {old!r}"


def assert_same_surface(new, old, where: str) -> None:
    """Two previews of the posed body (foxglove.SceneUpdate triangle lists) show the same surface.

    The preview is open3d's quadric decimation of the rest mesh, whose greedy collapse order turns
    a rounding difference in the rest vertices into a few different collapses, listed in another
    order: seen, 1508 of 1508 vertices, median distance to the nearest vertex of the other 2e-15 m
    and the largest 4.7 cm (one decimated edge)."""
    (new_mesh,), (old_mesh,) = new.entities[0].triangles, old.entities[0].triangles
    new_m, old_m = (np.array([[p.x, p.y, p.z] for p in mesh.points]) for mesh in (new_mesh, old_mesh))
    new_rgb, old_rgb = (np.array([[c.r, c.g, c.b] for c in mesh.colors]) for mesh in (new_mesh, old_mesh))
    assert abs(len(new_mesh.indices) - len(old_mesh.indices)) <= 0.02 * len(old_mesh.indices), where
    for a, b, a_rgb, b_rgb in ((new_m, old_m, new_rgb, old_rgb), (old_m, new_m, old_rgb, new_rgb)):
        distance_m, nearest = cKDTree(b).query(a)
        assert np.median(distance_m) < 1e-6 and distance_m.max() < 0.1, where
        assert np.abs(a_rgb - b_rgb[nearest]).mean() < 0.05, f"{where}: colours"


def test_example_recording_is_what_its_readme_command_makes(tmp_path, body):
    """Same messages from the same command. Images are compared decoded (JPEG bytes vary by encoder
    build); depth within one millimetre quantum (a rounding difference can cross a quantum's edge);
    the body preview as a surface (assert_same_surface); every other value with FLOAT_TOLERANCE."""
    text = (REPO / "examples" / "data" / "README.md").read_text()
    command = shlex.split(re.search(r"```bash\n(ppacap fly .*?)\n```", text).group(1))
    out = tmp_path / "flight.mcap"
    arguments = command[1 : command.index("--out")] + ["--out", str(out)]
    result = CliRunner().invoke(app, arguments)
    assert result.exit_code == 0, result.output
    fresh, committed = list(ArtifactReader(out)), list(ArtifactReader(EXAMPLE))
    assert [(m.topic, m.log_time_ns) for m in fresh] == [(m.topic, m.log_time_ns) for m in committed]
    for new, old in zip(fresh, committed):
        where = f"{new.topic} at {new.log_time_ns} ns"
        if new.topic in (topics.COLOR, topics.MASK):
            difference = decode_color(new.decode()).astype(int) - decode_color(old.decode())
            assert np.abs(difference).mean() < 1.0, where
        elif new.topic == topics.DEPTH:
            fresh_m, committed_m = decode_depth(new.decode()), decode_depth(old.decode())
            assert np.mean(np.isnan(fresh_m) != np.isnan(committed_m)) < 1e-3, where
            both = ~np.isnan(fresh_m) & ~np.isnan(committed_m)
            assert np.all(np.abs(fresh_m[both] - committed_m[both]) <= 0.001 + 1e-6), where
        elif new.topic == topics.LOG:
            assert new.decode().message == old.decode().message, where
        elif new.topic == topics.ACTOR_MESH:
            assert_same_surface(new.decode(), old.decode(), where)
        else:
            assert_close(new.decode().model_dump(), old.decode().model_dump(), where)


def test_info_of_the_example_matches_the_golden_file(monkeypatch):
    monkeypatch.chdir(REPO)
    result = CliRunner().invoke(app, ["info", "--format", "json", "examples/data/flight.mcap"])
    assert result.exit_code == 0, result.output
    golden = json.loads((REPO / "tests" / "golden" / "flight_info.json").read_text())
    (summary,) = json.loads(result.output)  # info of a zstd file: sizes vary with library builds
    (expected,) = golden
    assert summary.pop("size_bytes") > 0 and expected.pop("size_bytes") > 0  # varies with zstd/JPEG builds
    assert summary == expected


def page_commands(page: str) -> list[str]:
    """The `ppacap ...` lines of a docs page's bash blocks."""
    text = (REPO / "docs" / page).read_text()
    return [
        line for block in re.findall(r"```bash\n(.*?)```", text, re.DOTALL) for line in block.splitlines() if line.startswith("ppacap ")
    ]


def in_example_copy(monkeypatch, tmp_path) -> None:
    """Work in tmp_path, which holds a copy of examples/data/flight.mcap at the same relative path."""
    (tmp_path / "examples" / "data").mkdir(parents=True)
    (tmp_path / "examples" / "data" / "flight.mcap").write_bytes(EXAMPLE.read_bytes())
    monkeypatch.chdir(tmp_path)


def test_planning_page_commands_run(monkeypatch, tmp_path):
    """Each `ppacap plan` line of docs/planning.md runs as written (from a copy of examples/)."""
    commands = page_commands("planning.md")
    assert commands
    in_example_copy(monkeypatch, tmp_path)
    for command in commands:
        args = shlex.split(command)[1:]
        result = CliRunner().invoke(app, [*args, "--cache-dir", str(tmp_path / "cache")])
        assert result.exit_code == 0, (command, result.output)
        out = tmp_path / args[args.index("-o") + 1]
        assert sum(1 for _ in ArtifactReader(out).messages([topics.VIEW_PLAN])) > 10


def test_reconstruction_page_commands_run(monkeypatch, tmp_path):
    """The commands of docs/reconstruction.md run as written, in order (from a copy of examples/)."""
    commands = page_commands("reconstruction.md")
    assert [shlex.split(c)[1] for c in commands] == ["reconstruct", "eval", "fly", "reconstruct", "eval"]
    in_example_copy(monkeypatch, tmp_path)
    for command in commands:
        result = CliRunner().invoke(app, shlex.split(command)[1:])
        assert result.exit_code == 0, (command, result.output)
    assert (tmp_path / "recon.mcap").exists() and list((tmp_path / "ply").glob("*.ply"))
    assert (tmp_path / "eval-flight" / "flight_scores.csv").exists()
    assert (tmp_path / "body.glb").exists() and (tmp_path / "body.png").exists()
    assert (tmp_path / "eval-walk" / "flight_body_distance.png").exists()


def test_perception_page_commands_run(monkeypatch, tmp_path):
    """The commands of docs/perception.md run as written, in order (from a copy of examples/)."""
    commands = page_commands("perception.md")
    assert [shlex.split(c)[1] for c in commands] == ["detect", "localize", "heading", "track", "plan", "eval"]
    in_example_copy(monkeypatch, tmp_path)
    for command in commands:
        result = CliRunner().invoke(app, shlex.split(command)[1:])
        assert result.exit_code == 0, (command, result.output)
    plans = [m.decode() for m in ArtifactReader(tmp_path / "plan.mcap").messages([topics.VIEW_PLAN])]
    assert plans and all(p.status.name == "PLANNED" for p in plans[1:]), "the planner runs on the track"
    rows = (tmp_path / "eval-tracking" / "tracking.csv").read_text().splitlines()
    assert "position_rmse_m" in rows[0] and "yaw_mae_deg" in rows[0] and len(rows) == 3


def test_evaluation_page_commands_name_real_options():
    """The (long-running) commands of docs/evaluation.md: each subcommand and option exists."""
    commands = page_commands("evaluation.md")
    assert [shlex.split(c)[2] for c in commands] == ["correlation", "planners", "tracking", "flight"]
    for command in commands:
        words = shlex.split(command)
        result = CliRunner().invoke(app, [*words[1:3], "--help"])
        assert result.exit_code == 0, result.output
        for option in (w for w in words[3:] if w.startswith("-")):
            assert option in result.output, (command, option)


def test_readme_workflow_commands_name_real_options():
    """The README's other bash blocks: every command and option exists (the runs are tested elsewhere)."""
    text = (REPO / "README.md").read_text()
    blocks = re.findall(r"```bash\n(.*?)```", text, re.DOTALL)[1:]
    commands = [line.split("#")[0].strip() for block in blocks for line in block.splitlines() if line.startswith("ppacap ")]
    assert len(commands) >= 4
    for command in commands:
        words = shlex.split(command)
        path = [w for w in words[1:3] if not w.startswith("-") and not w.endswith((".mcap", ".toml"))]
        result = CliRunner().invoke(app, [*path, "--help"])
        assert result.exit_code == 0, (command, result.output)
        for option in (w for w in words if w.startswith("-")):
            assert option in result.output, (command, option)


def test_live_page_commands_name_real_options():
    commands = page_commands("live.md")
    assert commands
    for command in commands:
        words = shlex.split(command)
        result = CliRunner().invoke(app, [words[1], "--help"])
        assert result.exit_code == 0
        for option in (w for w in words if w.startswith("-")):
            assert option in result.output, (command, option)
