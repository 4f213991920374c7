"""The evaluation figures: each is written, sized and titled with its command; the trajectory's camera
heading is where the camera looked."""

from __future__ import annotations

import math

import numpy as np
import pytest
from PIL import Image

from conftest import EXAMPLE
from ppacap.evaluation.experiments import TABLE_I_PLANNERS
from ppacap.evaluation.plots import (
    DPI,
    correlation_figures,
    difference_reach,
    flights_box_figure,
    flights_difference_figure,
    planners_figure,
    png_title,
    trajectory_figure,
)
from ppacap.evaluation.scoring import FlightPaths, trajectories


def assert_figure(path, *, size_in: tuple[float, float], title: str) -> None:
    """A PNG of the figure's size in pixels whose title (its Title text) contains ``title``."""
    with Image.open(path) as image:
        assert image.format == "PNG" and image.size == (round(size_in[0] * DPI), round(size_in[1] * DPI))
    assert title in png_title(path)


def test_the_trajectory_of_the_example_flight_has_the_camera_looking_at_the_actor():
    paths = trajectories(EXAMPLE)
    assert len(paths.drone_stamp_ns) == len(paths.drone_xy_m) == len(paths.camera_heading_xy) > 20
    assert len(paths.actor_stamp_ns) == len(paths.actor_xy_m) > 20 and np.all(np.diff(paths.drone_stamp_ns) > 0)
    assert np.allclose(np.linalg.norm(paths.camera_heading_xy, axis=1), 1.0)
    actor = np.array([paths.actor_xy_m[np.searchsorted(paths.actor_stamp_ns, t).clip(0, len(paths.actor_stamp_ns) - 1)]
                      for t in paths.drone_stamp_ns])  # fmt: skip
    towards = (actor - paths.drone_xy_m) / np.linalg.norm(actor - paths.drone_xy_m, axis=1, keepdims=True)
    cosine = np.einsum("ij,ij->i", towards, paths.camera_heading_xy)
    assert np.median(cosine) > 0.9, "the live loop keeps the actor in view: the camera faces it"


def test_the_trajectory_figure_marks_each_second_even_without_an_actor(tmp_path):
    stamps = np.arange(0, 4_000_000_001, 100_000_000)
    xy = np.stack([np.linspace(0, 4, len(stamps)), np.zeros(len(stamps))], axis=1)
    paths = FlightPaths(stamps, xy, np.tile([0.0, 1.0], (len(stamps), 1)), np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
    out = trajectory_figure(paths, tmp_path / "t.png", command="ppacap eval flight real.mcap")
    assert_figure(out, size_in=(7.0, 7.5), title="ppacap eval flight real.mcap\ntop-down paths over 4.0 s")


def _planner_rows() -> list[dict]:
    rng = np.random.default_rng(0)
    return [
        {"preset": "quick", "body": "average", "seed": 0, "view": view, "planner": planner.value, "noise": noise,
         "coverage_pct": 10 + rng.normal(), "cd_mm": 25 + rng.normal()}
        for view in range(5) for planner in TABLE_I_PLANNERS for noise in (False, True)
    ]  # fmt: skip


def test_the_planners_figure_has_every_planner_with_and_without_noise(tmp_path):
    rows = _planner_rows()
    rows[0]["cd_mm"] = float("nan")  # a view with no points scores no Chamfer distance
    out = planners_figure(rows, tmp_path / "planners.png", command="ppacap eval planners --preset quick")
    assert_figure(out, size_in=(11.0, 5.0), title="ppacap eval planners --preset quick\nafter one planning step from 5 starts")


def test_the_correlation_figures_carry_the_command(tmp_path):
    rng = np.random.default_rng(1)
    variants = ("front_cos", "abs_cos", "pixel_density")
    rows = [{**{f"ppa_{m}_{v}": float(rng.random()) for m in ("mesh", "cuboid") for v in variants},
             "coverage": float(rng.random()), "pixels_per_triangle": float(rng.random())} for _ in range(6)]  # fmt: skip
    correlations = [{"ppa": v.replace("_", "-"), "model": m, "spearman_coverage": 0.5, "spearman_pixels_per_triangle": -0.25}
                    for v in variants for m in ("mesh", "cuboid")]  # fmt: skip
    figures = correlation_figures(rows, correlations, tmp_path, command="ppacap eval correlation --views 6")
    assert sorted(f.name for f in figures) == [f"correlation_{v}.png" for v in sorted(variants)]
    for figure in figures:
        assert_figure(figure, size_in=(7.0, 8.5), title="ppacap eval correlation --views 6\nPPA (")


def test_the_flights_box_figure_names_the_study(tmp_path):
    rows = [
        {"scenario": s, "label": p, "body": "average", "seed": i // 2, "view_coverage_pct": float(i)}
        for i, (s, p) in enumerate([("line", "greedy"), ("circle", "follow")] * 3)
    ]
    out = flights_box_figure(rows, "view_coverage_pct", "mean per-view coverage [%]", tmp_path / "f.png", command="ppacap eval flights")
    assert png_title(out) == "ppacap eval flights\nmean per-view coverage [%], 6 flights (1 body x 3 seeds a box)"


def test_the_flights_difference_figure_shows_each_planner_against_each_baseline(tmp_path):
    """A far-off planner (none, 40 mm worse) is drawn at the panel's edge, so the others keep their scale."""
    assert difference_reach([(40.0, 39.5, 40.5), (-1.0, -1.5, -0.5), (0.5, 0.0, 1.0)]) == pytest.approx(1.65)
    assert difference_reach([(3.0, 2.0, 4.0), (-2.0, -3.0, -1.0)]) == pytest.approx(4.4), "no outlier: every interval fits"
    assert difference_reach([(0.0, 0.0, 0.0)]) == 1.0, "two planners that flew alike still get an axis"

    def summary(label, scenario, difference):
        row = {"label": label, "scenario": scenario, "flights": 3}
        for baseline, value in (("greedy", difference), ("follow", math.nan)):
            key = f"window_cd_mm_vs_{baseline}"
            pairs = 0 if math.isnan(value) or label == baseline else 3
            row |= {key: value if pairs else math.nan, f"{key}_low": value - 0.5, f"{key}_high": value + 0.5, f"{key}_pairs": pairs}
        return row

    summaries = [
        summary(label, scenario, d) for scenario in ("line", "all") for label, d in (("none", 40.0), ("ppa", -1.0), ("greedy", 0.0))
    ]
    out = flights_difference_figure(
        summaries, "window_cd_mm", "Δ window CD [mm]", ("greedy", "follow"), tmp_path / "d.png", command="ppacap eval flights"
    )
    assert png_title(out).startswith(
        "ppacap eval flights\nΔ window CD [mm], planner minus baseline"
    ) and "up to 3 pairs a dot" in png_title(out)
