"""The closed-loop planner study (`ppacap eval flights`): cells, their cache, the paired statistics."""

from __future__ import annotations

import csv
import dataclasses
import math

import numpy as np
import pytest
from test_cli import assert_clean_error, run

from ppacap.bodyfit.wholebody import BodyOutput
from ppacap.evaluation.flights import (
    BODY_FIELDS,
    FlightsParams,
    FlightsPreset,
    markdown_table,
    paired_difference,
    study_cells,
    summary_rows,
)
from ppacap.evaluation.plots import png_title
from ppacap.evaluation.statistics import bootstrap_mean_ci
from ppacap.geometry.camera import CameraPreset
from ppacap.live.config import BodyParams, FlyPlanner
from ppacap.planning.ppa import Objective
from ppacap.sim.body import NAMED_SHAPES
from ppacap.sim.path import Scenario

TINY = ("--scenario", "line", "--body", "average", "--seed", "0", "--duration", "1", "--workers", "1")


def _flights(directory) -> list[dict]:
    return list(csv.DictReader((directory / "flights.csv").open()))


def test_a_tiny_study_runs_end_to_end_and_its_cache_flies_only_new_cells(tmp_path):
    cache = str(tmp_path / "cache")
    first = run("eval", "flights", "--planner", "greedy", "--planner", "follow", *TINY, "--cache-dir", cache, "-o", str(tmp_path / "a"))
    assert first.returncode == 0, first.stderr
    assert "2 flights (0 reused from the cache, 2 flown)" in first.stdout
    rows = _flights(tmp_path / "a")
    assert [r["label"] for r in rows] == ["greedy", "follow"]
    for row in rows:
        view, cumulative = float(row["view_coverage_pct"]), float(row["cumulative_coverage_pct"])
        assert 0.0 < view <= cumulative <= 100.0, row
        assert 15 <= int(row["frames"]) <= 16 and int(row["windows"]) > 0 and float(row["window_cd_mm"]) > 0.0
        assert 0.0 <= float(row["actor_in_view_pct"]) <= 100.0 and float(row["closest_approach_m"]) > 0.0
    assert "| greedy | line | 1 |" in (tmp_path / "a" / "flights.md").read_text()
    figures = list((tmp_path / "a").glob("flights_*.png"))
    assert all(math.isnan(float(r["body_cd_mm"])) for r in rows), "the quick preset builds no whole-body model"
    assert len(figures) == 8 and all(png_title(f).startswith("ppacap eval flights --preset quick\n") for f in figures)
    differences = sorted(f.name for f in figures if f.name.endswith("_differences.png"))
    assert differences == ["flights_cumulative_coverage_pct_differences.png", "flights_window_cd_mm_differences.png"]
    assert not any("body" in f.name for f in figures), "no empty plots of the whole-body model it did not build"

    again = run("eval", "flights", "--planner", "greedy", "--planner", "follow", *TINY, "--cache-dir", cache, "-o", str(tmp_path / "b"))
    assert "2 flights (2 reused from the cache, 0 flown)" in again.stdout, again.stdout
    assert _flights(tmp_path / "b") == rows

    extended = run("eval", "flights", "--planner", "greedy", "--planner", "follow", "--planner", "none", *TINY, "--cache-dir", cache,
                   "-o", str(tmp_path / "c"))  # fmt: skip
    assert "3 flights (2 reused from the cache, 1 flown)" in extended.stdout, extended.stdout
    assert _flights(tmp_path / "c")[:2] == rows and _flights(tmp_path / "c")[2]["label"] == "none"


def test_every_live_planner_joins_the_study_and_each_ppa_objective_is_its_own_planner():
    cells = study_cells(FlightsParams(preset=FlightsPreset.QUICK))
    labels = list(dict.fromkeys(c.label for c in cells))
    assert {c.planner for c in cells} == {p.value for p in FlyPlanner}
    assert {f"ppa-cuboid/{o.value}" for o in Objective} <= set(labels) and "greedy" in labels and "greedy/front-cos" not in labels
    assert len(cells) == len(labels) * 2 * 1 * 2, "the quick preset: 2 scenarios x 1 body x 2 seeds"
    full = study_cells(FlightsParams(preset=FlightsPreset.FULL, planners=[FlyPlanner.GREEDY]))
    assert len(full) == 4 * 3 * 3 and {c.duration_s for c in full} == {30.0} and {c.camera for c in full} == {"d435"}
    assert len({c.key for c in full}) == len(full), "every cell has its own cache entry"
    assert full[0].key != study_cells(FlightsParams(preset=FlightsPreset.FULL, planners=[FlyPlanner.GREEDY], duration_s=29.0))[0].key
    assert {c.whole_body for c in full} == {"fused"}
    lean = study_cells(FlightsParams(preset=FlightsPreset.FULL, planners=[FlyPlanner.GREEDY], whole_body=BodyOutput.NONE))
    assert {c.whole_body for c in lean} == {"none"} and lean[0].key != full[0].key, "--whole-body overrides the preset, in the key too"


def test_a_planner_with_its_objective_flies_that_objective_only():
    """The study's seven labels in one run: ppa-observed with the paper's objective beside ppa-cuboid with all three."""
    chosen = ["none", "ppa-cuboid", "ppa-observed/front-cos", "ppa-cuboid/abs-cos"]
    labels = list(dict.fromkeys(c.label for c in study_cells(FlightsParams(planners=chosen, seeds=[0], scenarios=[Scenario.LINE]))))
    assert labels == ["none", *(f"ppa-cuboid/{o.value}" for o in Objective), "ppa-observed/front-cos"], "in the order asked, each once"
    with pytest.raises(ValueError, match="unknown planner 'greedy/front-cos'"):
        FlightsParams(planners=["greedy/front-cos"])
    wrong = run("eval", "flights", "--planner", "ppa-cuboid/sideways", "-o", "unused")
    assert_clean_error(wrong, "error: --planner: unknown planner 'ppa-cuboid/sideways': one of ppa-cuboid,")


def test_a_cell_flies_its_planner_objective_scenario_body_and_seed():
    ppa, greedy = (c for c in study_cells(FlightsParams(planners=[FlyPlanner.PPA_CUBOID, FlyPlanner.GREEDY], objectives=[Objective.PIXEL_DENSITY],
                                                         scenarios=[Scenario.CIRCLE], bodies=["tall-male"], seeds=[4])))  # fmt: skip
    flight = ppa.flight_params()
    assert (
        flight.plan.planner is FlyPlanner.PPA_CUBOID
        and flight.plan.objective is Objective.PIXEL_DENSITY
        and ppa.label == "ppa-cuboid/pixel-density"
    )
    assert flight.camera.scenario is Scenario.CIRCLE and flight.seed == 4 and flight.camera_preset is CameraPreset.D435_424
    assert flight.camera.body == BodyParams.of(NAMED_SHAPES["tall-male"]) and flight.camera.duration_s == 3.0
    assert greedy.flight_params().plan.planner is FlyPlanner.GREEDY and greedy.objective == ""


def test_the_bootstrap_interval_is_reproducible_with_its_seed_and_contains_the_mean():
    values = np.random.default_rng(7).normal(1.0, 2.0, 12)
    mean, low, high = bootstrap_mean_ci(values, seed=3)
    assert math.isclose(mean, float(values.mean()), rel_tol=1e-12)
    assert low < mean < high
    assert bootstrap_mean_ci(values, seed=3) == (mean, low, high)
    assert bootstrap_mean_ci(values, seed=4) != (mean, low, high)
    narrow = bootstrap_mean_ci(values, seed=3, confidence=0.5)
    assert low < narrow[1] < narrow[2] < high


def _row(label: str, seed: int, coverage: float, cd: float, scenario: str = "line") -> dict:
    return {"label": label, "scenario": scenario, "body": "average", "seed": seed, "cumulative_coverage_pct": coverage, "window_cd_mm": cd}


def test_paired_differences_pair_the_same_cells_and_skip_missing_values():
    rows = [
        _row("greedy", 0, 10.0, 30.0), _row("greedy", 1, 12.0, 31.0), _row("greedy", 2, 11.0, 32.0),
        _row("ppa", 0, 13.0, math.nan), _row("ppa", 1, 13.0, 29.0), _row("ppa", 2, 15.0, 30.0), _row("ppa", 3, 99.0, 1.0),
    ]  # fmt: skip
    mean, low, high, pairs = paired_difference(rows, "ppa", "greedy", "cumulative_coverage_pct", seed=0)
    assert pairs == 3 and math.isclose(mean, (3.0 + 1.0 + 4.0) / 3) and low <= mean <= high
    mean, _, _, pairs = paired_difference(rows, "ppa", "greedy", "window_cd_mm", seed=0)
    assert pairs == 2 and math.isclose(mean, -2.0)
    assert paired_difference(rows, "ppa", "follow", "window_cd_mm", seed=0)[3] == 0


def test_the_table_has_a_row_per_planner_and_scenario_and_all_scenarios_together():
    rows = [_row(label, seed, 10.0 + seed + (label == "ppa"), 30.0, scenario) for scenario in ("line", "circle") for seed in (0, 1)
            for label in ("greedy", "follow", "ppa")]  # fmt: skip
    summaries = summary_rows(rows, seed=0)
    assert [(s["label"], s["scenario"]) for s in summaries][-3:] == [("greedy", "all"), ("follow", "all"), ("ppa", "all")]
    ppa_all = summaries[-1]
    assert ppa_all["flights"] == 4 and ppa_all["cumulative_coverage_pct_vs_greedy_pairs"] == 4
    assert math.isclose(ppa_all["cumulative_coverage_pct_vs_greedy"], 1.0) and math.isclose(
        ppa_all["cumulative_coverage_pct_vs_follow"], 1.0
    )
    table = markdown_table(summaries)
    assert len(table.splitlines()) == 2 + 9 and "| ppa | all | 4 | 11.50 | 30.00 | +1.00 [+1.00, +1.00] |" in table


def test_planners_are_compared_with_the_papers_and_the_whole_body_model_gets_its_own_table():
    rows = [
        {**_row(label, seed, 60.0 + 10 * (label == "ppa-complete/front-cos") + seed, 30.0),
         "body_coverage_pct": 30.0 + 5 * (label == "ppa-complete/front-cos"), "body_cd_mm": 20.0}
        for seed in (0, 1) for label in ("ppa-cuboid/front-cos", "ppa-complete/front-cos")
    ]  # fmt: skip
    summaries = summary_rows(rows, seed=0)
    complete = next(s for s in summaries if s["label"] == "ppa-complete/front-cos")
    assert math.isclose(complete["cumulative_coverage_pct_vs_ppa-cuboid/front-cos"], 10.0)
    assert math.isclose(complete["body_coverage_pct_vs_ppa-cuboid/front-cos"], 5.0)
    first, second = markdown_table(summaries).split("\n\n")
    assert "vs ppa-cuboid/front-cos" in first and "vs greedy" not in first, "only the baselines the study flew get columns"
    assert "body coverage [%]" in second and "| ppa-complete/front-cos | line | 2 | 35.00 | 20.00 | +5.00 [+5.00, +5.00] |" in second
    assert "body coverage" not in markdown_table(summary_rows([_row("greedy", 0, 1.0, 2.0)], seed=0)), "no model: no second table"


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (("--body", "nobody"), "unknown body shape nobody"),
        (("--scheduler", "http://example.org"), "--scheduler"),
        (("--duration", "0"), "--duration: Input should be greater than 0"),
    ],
)
def test_bad_study_options_are_one_error_line(tmp_path, args, fragment):
    assert_clean_error(run("eval", "flights", *args, "--cache-dir", str(tmp_path), "-o", str(tmp_path / "out")), fragment)


def test_cumulative_coverage_is_the_union_of_the_frames_and_ignores_windows():
    from conftest import EXAMPLE
    from ppacap.evaluation.scoring import TruthScorer, score_frames

    scorer = TruthScorer.from_flight(EXAMPLE, samples=500)
    assert scorer.cumulative_coverage == 0.0
    views = score_frames(EXAMPLE, scorer, every_n=10)
    seen = scorer.seen.copy()
    assert max(v.coverage for v in views) < scorer.cumulative_coverage <= sum(v.coverage for v in views)
    last = views[-1]
    truth_points = np.zeros((0, 3))
    scorer.score("window", last.stamp_ns, truth_points)
    assert np.array_equal(scorer.seen, seen), "a window's points are not what the camera saw"


def test_a_full_study_cell_builds_and_scores_the_whole_body_model(tmp_path, body):
    """The full preset's cells reconstruct the whole-body model and score it (nan only for follow, which records no track)."""
    from ppacap.evaluation.flights import flight_cell

    cells = study_cells(FlightsParams(preset=FlightsPreset.FULL, planners=[FlyPlanner.GREEDY], scenarios=[Scenario.LINE], bodies=["average"],
                                      seeds=[0], duration_s=2.0))  # fmt: skip
    assert [c.whole_body for c in cells] == ["fused"]
    cell = dataclasses.replace(cells[0], camera=CameraPreset.D435_424.value)
    row = flight_cell(cell)
    assert 0.0 < row["body_coverage_pct"] <= 100.0 and 0.0 < row["body_cd_mm"] < 200.0 and 0.0 < row["body_fit_cd_mm"] < 200.0, row
    lean = flight_cell(dataclasses.replace(cell, whole_body=BodyOutput.NONE.value))
    flight_fields = set(row) - set(BODY_FIELDS) - {"whole_body"}
    assert all(math.isnan(lean[f]) for f in BODY_FIELDS), lean
    assert {f: lean[f] for f in flight_fields} == {f: row[f] for f in flight_fields}, (
        "the cache's reuse of this cell without the model relies on it"
    )


def test_a_cell_without_the_whole_body_model_reuses_the_cached_cell_with_it(tmp_path):
    """Cells cached with the whole-body model serve the same study without it; the other way round they do not."""
    from ppacap.evaluation import flights

    lean = FlightsParams(planners=[FlyPlanner.GREEDY], scenarios=[Scenario.LINE], bodies=["average"], seeds=[3], whole_body=BodyOutput.NONE,
                         cache_dir=tmp_path)  # fmt: skip
    fused = lean.model_copy(update={"whole_body": BodyOutput.FUSED})
    [fused_cell] = study_cells(fused)
    row = {**dataclasses.asdict(fused_cell), "cumulative_coverage_pct": 71.5, **dict.fromkeys(BODY_FIELDS, 30.0)}
    flights._store(tmp_path, fused_cell, row, 12.0)

    study = flights.run_study(lean)
    [reused] = study.rows
    assert study.reused == 1 and study.computed_s == 0.0
    assert reused["whole_body"] == "none" and reused["cumulative_coverage_pct"] == 71.5
    assert all(math.isnan(reused[f]) for f in BODY_FIELDS), reused
    assert flights._cached(tmp_path, study_cells(lean)[0]) is not None
    lean_cell = dataclasses.replace(study_cells(lean)[0], seed=4)
    flights._store(tmp_path, lean_cell, {**dataclasses.asdict(lean_cell), **dict.fromkeys(BODY_FIELDS, math.nan)}, 9.0)
    assert flights._cached(tmp_path, dataclasses.replace(lean_cell, whole_body=BodyOutput.FUSED.value)) is None


def test_a_body_model_change_flies_again_only_the_cells_that_build_the_model(tmp_path, monkeypatch):
    """BODY_VERSION is in the key of the cells with the whole-body model only: bumping it keeps a study without the model."""
    from ppacap.evaluation import flights

    lean = flights.FlightCell("greedy", "", "line", "average", 0, 30.0, "d435", "none")
    assert lean.key == "f6b02fd0e479020e59225557fd76a0a1", "a lean cell's key changed: every cached study cell would be flown again"
    fused = dataclasses.replace(lean, whole_body=BodyOutput.FUSED.value)
    for cell in (lean, fused):
        flights._store(tmp_path, cell, {**dataclasses.asdict(cell), **dict.fromkeys(BODY_FIELDS, 1.0)}, 5.0)
    before = fused.key
    monkeypatch.setattr(flights, "BODY_VERSION", flights.BODY_VERSION + 1)
    assert fused.key != before and lean.key == "f6b02fd0e479020e59225557fd76a0a1"
    assert flights._cached(tmp_path, fused) is None, "a cell with the model is flown again after the model changed"
    assert flights._cached(tmp_path, lean) is not None
