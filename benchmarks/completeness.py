"""ppa-complete's one trade-off: completeness (cumulative coverage) against per-view quality, at a few weights.

Flies each scenario once per ``--completeness`` value with ``--planner ppa-complete`` and once with
ppa-cuboid (the baseline, in the same run), the study's flights (30 s, d435 640x480, the average
body, seed 0), and scores every frame against the truth as ``ppacap eval flights`` does. Prints one
JSON object per figure: {"bench": NAME, "value": V, "unit": U}, named
``completeness/<scenario>/<planner or weight>/<metric>``, where the metrics are the cumulative
coverage (the true triangles any frame covered), the mean per-view coverage (what the paper's PPA
optimizes), the actor in view and the closest approach of the camera to the actor's ground point.

    python benchmarks/completeness.py [--scenarios line circle] [--completeness 0 0.5 0.9 1] [--workers 2]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from ppacap.geometry.camera import CameraPreset
from ppacap.live.config import FlightParams, FlyPlanner, LivePlanParams, SimCameraConfig
from ppacap.planning.coverage import CoverageParams
from ppacap.sim.path import Scenario


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(value, 3), "unit": unit}), flush=True)


def fly_and_score(job: tuple[str, float | None, float, int]) -> tuple[str, str, dict[str, tuple[float, str]]]:
    """One flight (completeness None: ppa-cuboid) and its scores."""
    from ppacap.evaluation.scoring import TruthScorer, score_frames
    from ppacap.live.flight import run_flight

    scenario, completeness, duration_s, seed = job
    if completeness is None:
        plan, label = LivePlanParams(planner=FlyPlanner.PPA_CUBOID), "ppa-cuboid"
    else:
        plan = LivePlanParams(planner=FlyPlanner.PPA_COMPLETE, coverage=CoverageParams(completeness=completeness))
        label = f"ppa-complete-{completeness:g}"
    camera = SimCameraConfig(duration_s=duration_s, scenario=Scenario(scenario), mesh_rate_hz=0.0)
    params = FlightParams(camera=camera, camera_preset=CameraPreset.D435, plan=plan, seed=seed)
    with tempfile.TemporaryDirectory(prefix="ppacap-completeness-") as directory:
        path = Path(directory) / "flight.mcap"
        summary = run_flight(params, path)
        scorer = TruthScorer.from_flight(path)
        views = score_frames(path, scorer)
    return (
        scenario,
        label,
        {
            "cumulative-coverage": (100.0 * scorer.cumulative_coverage, "%"),
            "view-coverage": (100.0 * float(np.mean([v.coverage for v in views])), "%"),
            "actor-in-view": (100.0 * summary.actor_in_view, "%"),
            "closest-approach": (summary.min_range_m, "m"),
        },
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=["line", "circle"], choices=[s.value for s in Scenario])
    parser.add_argument("--completeness", nargs="+", type=float, default=[0.0, 0.5, 0.9, 1.0])
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per flight")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    jobs = [(scenario, c, args.duration, args.seed) for scenario in args.scenarios for c in [None, *args.completeness]]
    with ProcessPoolExecutor(args.workers) as pool:
        for scenario, label, figures in pool.map(fly_and_score, jobs):
            for metric, (value, unit) in figures.items():
                emit(f"completeness/{scenario}/{label}/{metric}", value, unit)


if __name__ == "__main__":
    main()
