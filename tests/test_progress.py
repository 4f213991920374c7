"""Long runs say how far they are, in their own units (a whole run without a terminal:
tests/test_reconstruct.py); warnings come as one summary line, with every one behind --verbose,
the same from a cached rerun."""

from __future__ import annotations

import re
import time

from test_cli import run

from conftest import EXAMPLE
from ppacap.cli import commands
from ppacap.pipeline.stage import StageWarning, warning_summary
from ppacap.progress import Progress


def test_a_plain_line_says_how_far_the_step_is_and_how_long_it_has_still_to_go():
    plain = commands._PlainProgress("train-heading")
    assert plain.line(100.0) is None, "nothing to say before the first report"
    plain.update(Progress(0, 10, "body shapes", "generating examples"), 100.0)
    assert plain.line(100.0) == "train-heading (generating examples): 0/10 body shapes, 0:00 elapsed"
    plain.update(Progress(5, 10, "body shapes", "generating examples"), 105.0)
    assert plain.line(105.0) == "train-heading (generating examples): 5/10 body shapes, 0:05 elapsed, about 0:05 left"
    plain.update(Progress(0, 40, "epochs", "training"), 111.0)  # a new phase: its own clock
    plain.update(Progress(20, 40, "epochs", "training"), 115.0)
    assert plain.line(115.0) == "train-heading (training): 20/40 epochs, 0:04 elapsed, about 0:04 left"
    assert plain.line(125.0) == "train-heading (training): 20/40 epochs, 0:14 elapsed, about 0:14 left", "stalled: the ETA grows"
    plain.update(Progress(7, None, "windows"), 130.0)
    assert plain.line(190.0) == "train-heading: 7/? windows, 1:00 elapsed"


def test_work_resumed_part_done_counts_its_rate_from_where_it_resumed():
    """A study whose cache holds 33 of 48 cells: no estimate until a cell is flown, then the rate of the flown ones."""
    plain = commands._PlainProgress("flying and scoring")
    plain.update(Progress(33, 48, "cells"), 0.0)
    assert plain.line(60.0) == "flying and scoring: 33/48 cells, 1:00 elapsed"
    plain.update(Progress(34, 48, "cells"), 120.0)
    assert plain.line(120.0) == "flying and scoring: 34/48 cells, 2:00 elapsed, about 28:00 left"


def test_plain_lines_come_while_the_count_stands_still(capsys):
    """A cell of `eval flights` flies for minutes: the lines go on meanwhile."""
    with commands._progress("flying and scoring", plain_every_s=0.05) as update:
        update(Progress(1, 4, "cells"))
        time.sleep(0.5)
    lines = capsys.readouterr().err.splitlines()
    assert lines and all(line.startswith("flying and scoring: 1/4 cells, 0:00 elapsed") for line in lines), lines


def test_work_that_ends_sooner_prints_no_progress_line(capsys):
    with commands._progress("trim") as update:
        update(Progress(1, 221, "messages"))
        update(Progress(221, 221, "messages"))
    assert capsys.readouterr().err == ""


def test_the_summary_counts_alike_warnings_and_shows_the_others_whole():
    warnings = [
        StageWarning("window at 0.1 s: frame at 0.0 s: fitness 0.2", "windows", "kept a recorded pose", "low fitness"),
        StageWarning("window at 0.3 s: frame at 0.2 s: RMSE 30 mm", "windows", "kept a recorded pose", "high RMSE"),
        StageWarning("window at 0.5 s: frame at 0.4 s: fitness 0.1", "windows", "kept a recorded pose", "low fitness"),
        StageWarning("frame at 0.6 s skipped: bad jpeg", "frames", "skipped", "unreadable image"),
        StageWarning("truncated at byte 1000; used the 10 messages before it", input=1),
    ]
    counts = {"windows": 50, "frames": 151, "messages": 900}
    assert warning_summary(warnings, counts, ["flight.mcap", "det.mcap"]) == [
        "3 of 50 windows kept a recorded pose: low fitness 2, high RMSE 1; 1 of 151 frames skipped: unreadable image 1",
        "det.mcap: truncated at byte 1000; used the 10 messages before it",
    ]
    assert warning_summary(warnings[:1], {}, []) == ["1 windows kept a recorded pose: low fitness 1"], "no count, no total"


def test_warnings_are_summarized_listed_with_verbose_and_repeated_from_the_cache(tmp_path):
    """A tight RMSE limit makes windows keep their recorded poses: one line says how many."""
    args = (
        "reconstruct",
        str(EXAMPLE),
        "-o",
        str(tmp_path / "r.mcap"),
        "--cache-dir",
        str(tmp_path / "c"),
        "--max-rmse-ratio",
        "1.0",
        "--body.model",
        "none",
    )

    def told(result) -> list[str]:
        return [line for line in result.stderr.splitlines() if not line.startswith("reconstruct: ")]

    first = run(*args)
    assert first.returncode == 0, first.stderr
    summary = told(first)
    match = re.fullmatch(r"warning: (\d+) of 10 windows kept a recorded pose: high RMSE (\d+)", summary[0])
    assert match and match[1] == match[2], summary
    assert summary[1:] == [f"({match[1]} warnings in all: --verbose lists them)"]
    again = run(*args)
    assert "didn't change" in again.stdout and told(again) == summary, "a cached rerun reports the same summary"
    verbose = told(run(*args, "--verbose"))
    assert len(verbose) == int(match[1]) and all(re.match(r"warning: window at \d+\.\d+ s: frame at .*RMSE", line) for line in verbose)
