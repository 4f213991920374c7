"""The paper's experiments: correlation and planner tables, on a process pool and on Dask alike."""

from __future__ import annotations

import csv

import numpy as np
import pytest
from test_cli import invoke

from ppacap.evaluation.experiments import TABLE_I_PLANNERS, PlannerCell, Preset, planner_cells, run_cells, summarize_planners
from ppacap.evaluation.plots import png_title
from ppacap.geometry.camera import CameraPreset
from ppacap.planning.models import ActorPose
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
    figures = list(tmp_path.glob("correlation_*.png"))
    assert len(figures) == 3 and all(
        png_title(f).startswith("ppacap eval correlation --preset quick --views 6 --seed 0\n") for f in figures
    )


def test_eval_planners_writes_the_table(tmp_path):
    result = invoke(
        "eval", "planners", "--views", "1", "--preset", "quick", "--workers", "1", "--body", "average", "--body", "short-female", "-o", str(tmp_path)
    )  # fmt: skip
    assert result.exit_code == 0, result.output
    summary = list(csv.DictReader((tmp_path / "planners.csv").open()))
    assert [(r["planner"], r["noise"]) for r in summary] == [(p.value, n) for p in TABLE_I_PLANNERS for n in ("False", "True")]
    assert all(r["count"] == "2" for r in summary), "one view for each of two bodies"
    cells = list(csv.DictReader((tmp_path / "planner_cells.csv").open()))
    assert {c["body"] for c in cells} == {"average", "short-female"}
    assert {"planner", "noise", "coverage_pct", "cd_mm", "count"} <= summary[0].keys()
    assert "| Coverage [%] |" in (tmp_path / "planners.md").read_text()
    assert png_title(tmp_path / "planners.png").startswith("ppacap eval planners --preset quick\nafter one planning step from 2 starts")


@pytest.mark.parametrize("preset", list(Preset))
def test_presets_sample_views_outside_the_safety_radius(preset):
    from ppacap.evaluation.experiments import PRESETS, sample_views

    spec = PRESETS[preset]
    views = sample_views(50, seed=0, range_m=spec.range_m)
    assert (abs(views).sum(1) > 0).all()
    assert ((views**2).sum(1) ** 0.5 >= spec.safe_radius_m - 1e-9).all()


def test_the_released_grid_is_48_starts_at_8_and_9_m_from_the_ground_point_half_of_them_on_r_safe():
    from ppacap.evaluation.experiments import PRESETS, start_views, world

    spec = PRESETS[Preset.RELEASED]
    views = start_views(Preset.RELEASED, None, seed=0)
    assert views.shape == (48, 3)
    range_m = np.linalg.norm(views, axis=1)
    elevation_deg = np.degrees(np.arcsin(views[:, 2] / range_m))
    azimuth_deg = np.degrees(np.arctan2(views[:, 1], views[:, 0])) % 360
    for values, expected in ((range_m, (8.0, 9.0)), (elevation_deg, (30.0, 60.0))):
        assert np.allclose(np.sort(values), np.repeat(expected, 24), atol=1e-9)
    assert np.allclose(np.unique(azimuth_deg.round(6)), np.arange(0, 360, 30), atol=1e-6)
    assert len({tuple(v) for v in views.round(6)}) == 48, "no start twice"
    w = world(CameraPreset.D435_424)
    starts = np.array([w.offset(v, origin=spec.views_from) for v in views])
    from_ground_m = np.linalg.norm(starts - w.pose.ground_m, axis=1)
    assert np.isclose(from_ground_m, spec.safe_radius_m, atol=1e-9).sum() == 24 and (from_ground_m >= spec.safe_radius_m - 1e-9).all()
    assert (spec.camera, spec.safe_radius_m, spec.max_step_m) == (CameraPreset.PAPER, 8.0, 2.0)
    assert np.array_equal(start_views(Preset.RELEASED, None, seed=7), views), "a grid, not sampled"


def _inputs(preset: Preset) -> list[tuple[PlannerCell, np.ndarray, np.ndarray, ActorPose]]:
    from ppacap.evaluation.experiments import planner_inputs, world

    w = world(CameraPreset.D435_424)
    cells = planner_cells(preset, None if preset is Preset.RELEASED else 48, seed=0, planners=(Planner.NONE, Planner.GREEDY))
    return [(cell, *planner_inputs(cell, w)) for cell in cells]


def test_noise_goes_to_the_camera_under_released_and_to_the_actor_under_paper():
    from ppacap.evaluation.experiments import world

    truth = world(CameraPreset.D435_424).pose
    for preset in (Preset.RELEASED, Preset.PAPER):
        inputs = _inputs(preset)
        for cell, start, given, estimate in inputs:
            if not cell.noise:
                assert np.array_equal(given, start) and estimate == truth
            elif preset is Preset.RELEASED:
                assert estimate == truth and not np.allclose(given, start)
            else:
                assert np.array_equal(given, start) and estimate.height_m == truth.height_m
                assert (estimate.x_m, estimate.y_m, estimate.yaw_rad) != (truth.x_m, truth.y_m, truth.yaw_rad)
        noisy = [(c, s, g, e) for c, s, g, e in inputs if c.noise]
        by_view = {}
        for cell, _, given, estimate in noisy:
            by_view.setdefault(cell.view, set()).add((tuple(given), estimate))
        assert all(len(drawn) == 1 for drawn in by_view.values()), "one draw per start, the same for every planner"
        if preset is Preset.RELEASED:
            errors = np.array([g - s for c, s, g, _ in noisy if c.planner is Planner.NONE])
            assert errors.shape == (48, 3) and 0.5 < errors.std() < 0.7 and abs(errors.mean()) < 0.15, "N(0, 0.6) on x, y, z"
        else:
            errors = np.array([(e.x_m, e.y_m, e.yaw_rad) for c, _, _, e in noisy if c.planner is Planner.NONE])
            assert errors.shape == (48, 3) and 0.4 < errors.std() < 0.6, "N(0, 0.5) on x, y, yaw"


def test_kendall_tau_is_1_for_the_papers_ordering_and_minus_1_for_its_reverse():
    from ppacap.evaluation.experiments import PAPER_TABLE_I, kendall_taus
    from ppacap.evaluation.statistics import kendall_tau

    assert kendall_tau([1, 2, 3, 4], [10, 20, 30, 40]) == pytest.approx(1.0)
    assert kendall_tau([1, 2, 3, 4], [40, 30, 20, 10]) == pytest.approx(-1.0)
    assert kendall_tau([1, 2, 3, 4], [1, 3, 2, 4]) == pytest.approx(4 / 6), "one discordant pair of six"
    for sign, expected in ((1.0, 1.0), (-1.0, -1.0)):
        summary = [
            {"planner": p.value, "noise": noise, metric: sign * values[p], "count": 1}
            for (metric, noise), values in PAPER_TABLE_I.items() for p in TABLE_I_PLANNERS
        ]  # fmt: skip
        merged: dict[tuple[str, bool], dict] = {}
        for row in summary:
            merged.setdefault((row["planner"], row["noise"]), {}).update(row)
        taus = kendall_taus(list(merged.values()))
        assert len(taus) == 4 and all(t["kendall_tau"] == pytest.approx(expected) for t in taus), taus


def test_the_bootstrap_interval_contains_the_mean_and_is_reproducible_with_its_seed():
    from ppacap.evaluation.statistics import bootstrap_mean_ci

    values = np.random.default_rng(4).normal(0.3, 1.0, 60)
    mean, low, high = bootstrap_mean_ci(values, seed=1)
    assert mean == pytest.approx(values.mean()) and low < mean < high
    assert bootstrap_mean_ci(values, seed=1) == (mean, low, high)
    assert bootstrap_mean_ci(values, seed=2) != (mean, low, high)
    wide = bootstrap_mean_ci(values, seed=1, confidence=0.99)
    assert wide[1] < low and high < wide[2], "a higher confidence gives a wider interval"
    assert high - low == pytest.approx(2 * 1.96 * values.std() / len(values) ** 0.5, rel=0.2), "about the normal interval"
    assert bootstrap_mean_ci(np.full(5, 2.5), seed=0) == pytest.approx((2.5, 2.5, 2.5))


def test_the_paired_difference_compares_two_planners_from_the_same_starts():
    from ppacap.evaluation.experiments import paired_differences

    rows = [
        {"planner": planner.value, "noise": noise, "seed": 0, "body": "average", "view": view,
         "coverage_pct": 10.0 + view + (0.5 if planner is Planner.PPA_CUBOID else 0.0), "cd_mm": 20.0 - view}
        for view in range(5) for noise in (False, True) for planner in (Planner.GREEDY, Planner.PPA_CUBOID)
    ]  # fmt: skip
    differences = {(d["metric"], d["noise"]): d for d in paired_differences(rows, seed=0)}
    assert set(differences) == {(m, n) for m in ("coverage_pct", "cd_mm") for n in (False, True)}
    coverage = differences[("coverage_pct", False)]
    assert (coverage["mean"], coverage["ci_low"], coverage["ci_high"], coverage["pairs"]) == pytest.approx((0.5, 0.5, 0.5, 5))
    assert differences[("cd_mm", True)]["mean"] == pytest.approx(0.0), "the views differ, the planners do not"


def test_eval_planners_released_runs_end_to_end_on_a_reduced_grid(tmp_path, monkeypatch):
    """The released protocol through the command on 1 of its 48 starts, filmed by the small test camera
    (the 1920x1080 camera makes the upper bounds take minutes); the grid, step, R_safe and noise are the preset's."""
    from dataclasses import replace

    from ppacap.evaluation import experiments

    spec = experiments.PRESETS[Preset.RELEASED]
    reduced = replace(spec, camera=CameraPreset.D435_424, enum_directions=8, start_grid=experiments.StartGrid((8.0,), (30.0,), 1))
    monkeypatch.setitem(experiments.PRESETS, Preset.RELEASED, reduced)
    result = invoke("eval", "planners", "--preset", "released", "--workers", "1", "-o", str(tmp_path))
    assert result.exit_code == 0, result.output
    cells = list(csv.DictReader((tmp_path / "planner_cells.csv").open()))
    assert len(cells) == 12 and {c["view"] for c in cells} == {"0"} and {c["preset"] for c in cells} == {"released"}
    moved = {(c["planner"], c["noise"]): float(c["moved_m"]) for c in cells}
    assert moved[("none", "False")] == 0.0 and moved[("greedy", "False")] == 0.0, "the start lies on R_safe"
    assert moved[("none", "True")] > 0.0, "with camera noise, even staying scores the camera where the planner was told it is"
    noiseless = [moved[(p.value, "False")] for p in TABLE_I_PLANNERS]
    assert max(noiseless) <= 2.0 + 1e-9 and max(noiseless) > 1.0 + 1e-6, "one step of T = 2 m, longer than the paper's 1 m"
    report = (tmp_path / "planners.md").read_text()
    for fragment in ("| Coverage [%] |", "| Kendall tau vs the paper's Table I |", "| ppa-cuboid - greedy, mean [95 % bootstrap CI] |"):
        assert fragment in report and fragment in result.output
    assert "preset released, 1 views" in report


def test_eval_planners_released_refuses_views(tmp_path):
    from test_cli import assert_clean_error, run

    assert_clean_error(run("eval", "planners", "--preset", "released", "--views", "3", "-o", str(tmp_path)), "fixed grid of 48")


def _thread_variables(_cell: int) -> dict[str, str | None]:
    import os

    from ppacap.evaluation.cells import THREAD_VARIABLES

    return {name: os.environ.get(name) for name in THREAD_VARIABLES}


def test_pool_workers_share_the_cores_instead_of_each_taking_them_all(monkeypatch):
    """Each of N pool workers sizes its thread pools to cores // N (two cells on 2 cores ran 1.7x
    faster so); a size the user set reaches the workers unchanged, and this process is left as it was."""
    import os

    from ppacap.evaluation.cells import THREAD_VARIABLES, map_cells

    for name in THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "3")
    seen: dict[int, dict[str, str | None]] = {}
    map_cells(_thread_variables, [0, 1], on_result=seen.__setitem__, workers=2)
    share = str(max(1, (os.cpu_count() or 1) // 2))
    assert seen[0] == seen[1] == {"OMP_NUM_THREADS": share, "OPENBLAS_NUM_THREADS": share, "MKL_NUM_THREADS": "3"}
    assert "OMP_NUM_THREADS" not in os.environ and os.environ["MKL_NUM_THREADS"] == "3"
