"""The paper's experiments: correlation and planner tables, on a process pool and on Dask alike."""

from __future__ import annotations

import csv

import pytest
from test_cli import invoke

from ppacap.evaluation.experiments import Preset, planner_cells, run_cells, summarize_planners
from ppacap.planning.planners import Planner


def test_cells_give_the_same_rows_on_a_process_pool_and_on_a_dask_cluster():
    from distributed import LocalCluster

    cells = planner_cells(Preset.QUICK, 2, seed=3, planners=(Planner.NONE, Planner.PPA_CUBOID, Planner.ENUM_COVERAGE))
    assert len(cells) == 12
    local = run_cells(cells, workers=2)
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        on_dask = run_cells(cells, scheduler=cluster.scheduler_address)
    assert on_dask == local
    assert local == run_cells(cells, workers=1), "and in this process"
    summary = {(s["planner"], s["noise"]): s for s in summarize_planners(local)}
    assert summary[("none", False)]["count"] == 2
    assert summary[("enum-coverage", False)]["coverage_pct"] >= summary[("none", False)]["coverage_pct"], "the upper bound"


def test_the_enumeration_bounds_bound_every_planner_on_every_view():
    """enum-coverage covers at least as much as any planner, enum-cd has at most any planner's Chamfer
    distance, from every view, with and without noise on the actor pose the planners are given.
    From a start that noise puts inside R_safe every moving planner makes the same recovery move,
    and only ``none`` (which stays inside) is left out: it breaks the constraint the bound keeps."""
    rows = run_cells(planner_cells(Preset.QUICK, 6, seed=5), workers=2)
    by_view: dict[tuple[int, bool], dict[str, dict]] = {}
    for row in rows:
        by_view.setdefault((row["view"], row["noise"]), {})[row["planner"]] = row
    assert len(by_view) == 12
    for (view, noise), planners in by_view.items():
        if planners["enum-coverage"]["status"] == "RECOVERY":
            assert len({(r["coverage_pct"], r["cd_mm"]) for name, r in planners.items() if name != "none"}) == 1
            continue
        best_coverage = max(r["coverage_pct"] for r in planners.values())
        best_cd = min(r["cd_mm"] for r in planners.values())
        assert planners["enum-coverage"]["coverage_pct"] >= best_coverage - 1e-9, (view, noise, planners)
        assert planners["enum-cd"]["cd_mm"] <= best_cd + 1e-9, (view, noise, planners)


def test_eval_correlation_writes_the_table_and_figures(tmp_path):
    result = invoke("eval", "correlation", "--views", "6", "--preset", "quick", "-o", str(tmp_path))
    assert result.exit_code == 0, result.output
    rows = list(csv.DictReader((tmp_path / "correlation.csv").open()))
    assert len(rows) == 6 and {"coverage", "pixels_per_triangle", "ppa_mesh_front_cos", "ppa_cuboid_pixel_density"} <= rows[0].keys()
    spearman = list(csv.DictReader((tmp_path / "correlation_spearman.csv").open()))
    assert len(spearman) == 6 and all(-1 <= float(r["spearman_coverage"]) <= 1 for r in spearman)
    assert len(list(tmp_path.glob("correlation_*.png"))) == 3


def test_eval_planners_writes_the_table(tmp_path):
    result = invoke(
        "eval", "planners", "--views", "1", "--preset", "quick", "--workers", "1", "--body", "average", "--body", "short-female", "-o", str(tmp_path)
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    summary = list(csv.DictReader((tmp_path / "planners.csv").open()))
    assert [(r["planner"], r["noise"]) for r in summary] == [(p.value, n) for p in Planner for n in ("False", "True")]
    assert all(r["count"] == "2" for r in summary), "one view for each of two bodies"
    cells = list(csv.DictReader((tmp_path / "planner_cells.csv").open()))
    assert {c["body"] for c in cells} == {"average", "short-female"}
    assert {"planner", "noise", "coverage_pct", "cd_mm", "count"} <= summary[0].keys()
    assert "| Coverage [%] |" in (tmp_path / "planners.md").read_text()


@pytest.mark.parametrize("preset", list(Preset))
def test_presets_sample_views_outside_the_safety_radius(preset):
    from ppacap.evaluation.experiments import PRESETS, sample_views

    spec = PRESETS[preset]
    views = sample_views(50, seed=0, range_m=spec.range_m)
    assert (abs(views).sum(1) > 0).all()
    assert ((views**2).sum(1) ** 0.5 >= spec.safe_radius_m - 1e-9).all()
