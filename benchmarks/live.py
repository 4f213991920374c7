"""Live-loop latency: frame to setpoint, d435 (640x480) frames at 15 Hz, per detector.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}. The ppa-cuboid
planner flies the line, circle and waypoints walks for --duration s with each --detector,
paced to the wall clock (frames arrive at 15 Hz, as from the camera, while the recorder encodes
and writes on the other core); p50 and p99 are over all frames of the three flights. The
baselines in the same run: the loop with planner none (detect, localize, heading, track and
safety, no planning) and the truth detector, and the truth detector with ppa-cuboid.

    python benchmarks/live.py [--duration 30] [--detector truth --detector pose]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.live.config import FlightParams, FlyPlanner, LivePlanParams, SimCameraConfig
from ppacap.live.flight import run_flight
from ppacap.messages.ppacap import LoopStep
from ppacap.sim.path import Scenario
from ppacap.stages.perception import DetectBackend, DetectParams


def latencies_ms(planner: FlyPlanner, detector: DetectBackend, duration_s: float, directory: Path) -> list[float]:
    out = []
    for seed, scenario in enumerate((Scenario.LINE, Scenario.CIRCLE, Scenario.WAYPOINTS)):
        path = directory / f"{planner.value}-{detector.value}-{scenario.value}.mcap"
        camera = SimCameraConfig(duration_s=duration_s, scenario=scenario, mesh_rate_hz=0.0)
        params = FlightParams(camera=camera, seed=seed, plan=LivePlanParams(planner=planner), detector=DetectParams(backend=detector))
        run_flight(params, path, realtime=True)
        out += [raw.decode_as(LoopStep).latency_ms for raw in ArtifactReader(path).messages([topics.LOOP_STEP])]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--detector", type=DetectBackend, action="append", help="detectors to fly ppa-cuboid with (default: truth, pose)")
    args = parser.parse_args()
    runs = [(FlyPlanner.NONE, DetectBackend.TRUTH, "live.baseline_no_planning")] + [
        (FlyPlanner.PPA_CUBOID, detector, "live.ppa_cuboid" if detector is DetectBackend.TRUTH else f"live.ppa_cuboid_{detector.value}")
        for detector in args.detector or [DetectBackend.TRUTH, DetectBackend("pose")]
    ]
    with tempfile.TemporaryDirectory() as tmp:
        for planner, detector, name in runs:
            values = np.asarray(latencies_ms(planner, detector, args.duration, Path(tmp)))
            p50, p99 = np.percentile(values, [50, 99])
            for suffix, value, unit in (
                ("p50", p50, "ms"),
                ("p99", p99, "ms"),
                ("max", values.max(), "ms"),
                ("frames", len(values), "frames"),
            ):
                print(json.dumps({"bench": f"{name}_{suffix}", "value": round(float(value), 3), "unit": unit}), flush=True)


if __name__ == "__main__":
    main()
