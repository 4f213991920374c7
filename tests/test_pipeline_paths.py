"""A pipeline file writes only inside its workdir unless the user allows more on the command line."""

from __future__ import annotations

from pathlib import Path

import pytest
from test_cli import assert_clean_error, run

from conftest import EXAMPLE
from ppacap.errors import PpacapError
from ppacap.pipeline.graph import OutputScope, load_pipeline
from ppacap.stages import STAGES


def pipeline(tmp_path: Path, output: str, *, workdir: str = ".", source: str = "in.mcap") -> Path:
    project = tmp_path / "project" / "stages"
    project.mkdir(parents=True)
    (project / "in.mcap").write_bytes(EXAMPLE.read_bytes())
    path = project / "p.toml"
    path.write_text(
        f"workdir = {workdir!r}\n[stages.t]\nstage = 'trim'\ninputs = [{source!r}]\noutput = {output!r}\nparams = {{ end_s = 0.2 }}\n"
    )
    return path


@pytest.mark.parametrize(
    ("output", "workdir", "fragment"),
    [
        ("../../escaped.mcap", ".", "output '../../escaped.mcap' lies outside the workdir"),
        ("ABSOLUTE", ".", "lies outside the workdir"),
        ("tmp/escaped.mcap", "/", "workdir '/' is absolute"),
        ("sub/../../escaped.mcap", ".", "lies outside the workdir"),
    ],
)  # fmt: skip
def test_outputs_outside_the_workdir_are_refused_and_nothing_is_written(tmp_path, output, workdir, fragment):
    output = output.replace("ABSOLUTE", str(tmp_path / "escaped.mcap"))
    path = pipeline(tmp_path, output, workdir=workdir)
    assert_clean_error(run("run", str(path), "--cache-dir", str(tmp_path / "cache")), fragment)
    assert not list(tmp_path.rglob("escaped.mcap"))


def test_an_output_through_a_symlink_leading_out_is_refused(tmp_path):
    path = pipeline(tmp_path, "link/escaped.mcap")
    (tmp_path / "outside").mkdir()
    (path.parent / "link").symlink_to(tmp_path / "outside")
    assert_clean_error(run("run", str(path), "--cache-dir", str(tmp_path / "cache")), "lies outside the workdir")
    assert not list((tmp_path / "outside").iterdir())


def test_output_scope_anywhere_allows_absolute_paths(tmp_path):
    target = tmp_path / "elsewhere" / "out.mcap"
    path = pipeline(tmp_path, str(target))
    with pytest.raises(PpacapError, match="outside the workdir"):
        load_pipeline(path, stages=STAGES)
    assert load_pipeline(path, stages=STAGES, outputs=OutputScope.ANYWHERE).nodes["t"].output == target
    result = run("run", str(path), "--output-scope", "anywhere", "--cache-dir", str(tmp_path / "cache"))
    assert result.returncode == 0 and target.exists()


def test_a_workdir_above_the_pipeline_file_keeps_working(tmp_path):
    path = pipeline(tmp_path, "build/out.mcap", workdir="..", source="stages/in.mcap")
    result = run("run", str(path), "--cache-dir", str(tmp_path / "cache"))
    assert result.returncode == 0, result.stderr
    assert (tmp_path / "project" / "build" / "out.mcap").exists()
