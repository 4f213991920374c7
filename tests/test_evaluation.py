"""The eval commands' statistics and parameters, on hand-made rows (no simulation, no rendering)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError
from test_cli import assert_clean_error, run

from ppacap.errors import PpacapError
from ppacap.evaluation.experiments import TABLE_I_PLANNERS, PlannersParams, Preset, spearman_table, sweep_cells
from ppacap.evaluation.scoring import (
    TrackingEvalParams,
    TrackingScore,
    ViewScore,
    check_body_names,
    summarize_scores,
    tracking_totals,
)
from ppacap.planning.ppa import Objective
from ppacap.sim.body import NAMED_SHAPES


def test_flight_summary_averages_each_source_views_first():
    scores = [
        ViewScore("window", 3, 900, 0.5, 12.0, 10.0, 14.0),
        ViewScore("frame", 1, 100, 0.2, 30.0, 20.0, 40.0),
        ViewScore("frame", 2, 300, 0.4, 50.0, 40.0, 60.0),
    ]
    views, windows = summarize_scores(scores)
    assert (views.source, views.label, views.count) == ("frame", "recorded views", 2)
    assert (views.points, views.coverage, views.chamfer_mm) == pytest.approx((200.0, 0.3, 40.0))
    assert (views.chamfer_forward_mm, views.chamfer_backward_mm) == pytest.approx((30.0, 50.0))
    assert (windows.label, windows.count, windows.points, windows.coverage) == ("reconstruction windows", 1, 900.0, 0.5)
    assert [s.source for s in summarize_scores(scores[1:])] == ["frame"], "a source without scores is left out"


def test_tracking_totals_weight_each_walk_by_its_frames():
    scores = [
        TrackingScore("line", "average", "observation", 10, 1.0, 10.0, 5),
        TrackingScore("circle", "average", "observation", 30, 2.0, 20.0, 15),
        TrackingScore("line", "average", "track", 10, 0.5, 4.0, 10),
        TrackingScore("circle", "average", "track", 30, 0.5, 8.0, 30),
    ]
    observation, track = tracking_totals(scores)
    assert (observation.scenario, observation.body, observation.source) == ("all", "all", "observation")
    assert (observation.frames, observation.yaw_frames) == (40, 20)
    assert observation.position_rmse_m == pytest.approx(math.sqrt((10 * 1.0 + 30 * 4.0) / 40))
    assert observation.yaw_mae_deg == pytest.approx((5 * 10.0 + 15 * 20.0) / 20)
    assert (track.position_rmse_m, track.yaw_mae_deg) == pytest.approx((0.5, 7.0))


def test_tracking_totals_skip_walks_without_frames_and_are_nan_without_any():
    scores = [
        TrackingScore("line", "average", "observation", 10, 1.0, 10.0, 5),
        TrackingScore("circle", "average", "observation", 20, 1.0, math.nan, 0),
        TrackingScore("line", "average", "track", 0, math.nan, math.nan, 0),
    ]
    observation, track = tracking_totals(scores)
    assert (observation.position_rmse_m, observation.yaw_mae_deg) == pytest.approx((1.0, 10.0)), "a walk without yaw adds none"
    assert track.frames == 0 and math.isnan(track.position_rmse_m) and math.isnan(track.yaw_mae_deg)


def test_tracking_totals_keep_detectors_apart_and_count_detections():
    scores = [
        TrackingScore("line", "average", "track", 10, 0.1, 2.0, 10, "truth", 10, 10, 2.0),
        TrackingScore("line", "average", "track", 8, 0.3, 9.0, 8, "pose", 10, 8, 3.0),
        TrackingScore("circle", "average", "track", 10, 0.1, 3.0, 10, "pose", 12, 2, 6.0),
    ]
    totals = {(t.detector, t.source): t for t in tracking_totals(scores)}
    assert set(totals) == {("truth", "observation"), ("truth", "track"), ("pose", "observation"), ("pose", "track")}
    pose = totals["pose", "track"]
    assert (pose.in_view_frames, pose.detected_frames, pose.detection_rate) == (22, 10, pytest.approx(10 / 22))
    assert pose.keypoint_error_px == pytest.approx((8 * 3.0 + 2 * 6.0) / 10), "each walk weighs by its detections"
    assert totals["truth", "track"].detection_rate == 1.0 and totals["truth", "observation"].frames == 0


def test_keypoint_errors_count_only_joints_both_see():
    from ppacap.evaluation.scoring import keypoint_errors_px
    from ppacap.messages.ppacap import BoundingBox, Detection, Keypoint2D

    box = BoundingBox(x_min_px=0.0, y_min_px=0.0, x_max_px=10.0, y_max_px=10.0)

    def detection(stamp_ns: int, points: list[tuple[float, float, bool]]) -> Detection:
        keypoints = [Keypoint2D(x_px=x, y_px=y, score=1.0, visible=v) for x, y, v in points] + [
            Keypoint2D(x_px=0.0, y_px=0.0, score=0.0, visible=False)
        ] * (17 - len(points))
        return Detection(stamp_ns=stamp_ns, frame_id="camera", bbox=box, score=1.0, keypoints=keypoints, backend="t")

    truth = [detection(1, [(0.0, 0.0, True), (5.0, 5.0, True), (9.0, 9.0, False)])]
    found = [detection(1, [(3.0, 4.0, True), (5.0, 5.0, False), (1.0, 1.0, True)]), detection(2, [(0.0, 0.0, True)])]
    assert keypoint_errors_px(truth, found) == [5.0], "hidden in either, or a frame without truth, counts nothing"


def test_spearman_table_has_one_row_per_objective_and_model():
    rng = np.random.default_rng(7)
    coverage = rng.uniform(0.0, 1.0, 8)
    pixels = rng.uniform(1.0, 9.0, 8)
    rows = []
    for c, p in zip(coverage, pixels, strict=True):
        row = {"coverage": c, "pixels_per_triangle": p}
        for objective in Objective:
            variant = objective.value.replace("-", "_")
            row[f"ppa_mesh_{variant}"] = 2.0 * c  # ranks as coverage
            row[f"ppa_cuboid_{variant}"] = -p  # ranks against points per triangle
        rows.append(row)
    table = spearman_table(rows)
    assert [(r["ppa"], r["model"]) for r in table] == [(o.value, m) for o in Objective for m in ("mesh", "cuboid")]
    mesh = [r for r in table if r["model"] == "mesh"]
    cuboid = [r for r in table if r["model"] == "cuboid"]
    assert all(r["spearman_coverage"] == pytest.approx(1.0) for r in mesh)
    assert all(r["spearman_pixels_per_triangle"] == pytest.approx(-1.0) for r in cuboid)


def test_unknown_body_names_are_a_user_error_naming_them():
    assert check_body_names(("short-female", "average")) == ["short-female", "average"]
    with pytest.raises(PpacapError) as error:
        check_body_names(["average", "tall", "nobody"])
    assert str(error.value) == "unknown body shape tall, nobody: choose from average, tall-male, short-female"


def test_sweep_cells_run_seed_by_seed_and_body_by_body():
    params = PlannersParams(views=1, preset=Preset.QUICK, seeds=[3, 1], bodies=["short-female", "average"])
    cells = sweep_cells(params)
    per_slice = 2 * len(TABLE_I_PLANNERS)
    assert len(cells) == 2 * 2 * per_slice
    assert [(c.seed, c.body) for c in cells[::per_slice]] == [(3, "short-female"), (3, "average"), (1, "short-female"), (1, "average")]
    with pytest.raises(PpacapError, match="unknown body shape tall"):
        sweep_cells(params.model_copy(update={"bodies": ["tall"]}))


def test_eval_params_defaults_and_bounds():
    assert TrackingEvalParams().bodies == list(NAMED_SHAPES)
    assert PlannersParams().seeds == [0] and PlannersParams().bodies == ["average"]
    with pytest.raises(ValidationError):
        PlannersParams(seeds=[0, -1])


def test_eval_options_name_the_option_they_refuse():
    assert_clean_error(run("eval", "correlation", "--views", "2"), "--views: Input should be greater than or equal to 3")
    assert_clean_error(run("eval", "planners", "--seed", "0", "--seed", "-1"), "--seed: Input should be greater than or equal to 0")
    assert_clean_error(run("eval", "tracking", "--duration", "0.5"), "--duration: Input should be greater than or equal to 1")
    assert_clean_error(
        run("eval", "planners", "--body", "nobody"), "unknown body shape nobody: choose from average, tall-male, short-female"
    )
