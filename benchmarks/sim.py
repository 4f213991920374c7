"""Simulator speed: a d435 flight at 15 Hz, rendering + encoding + writing included.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}. The realtime factor
is simulated seconds per wall second, median over --repeats flights, of the flight loop and
also with the per-flight setup (body model for the shape, path); the once-per-process model
load is reported on its own. The baseline in the same run is the rendering alone.

    python benchmarks/sim.py [--duration 30] [--repeats 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from ppacap.geometry.camera import CameraPreset
from ppacap.geometry.transforms import look_at_rotation, make_transform
from ppacap.live.config import FlightParams, FlyPlanner, LivePlanParams, SimCameraConfig
from ppacap.live.flight import run_flight
from ppacap.sim.actor import Actor
from ppacap.sim.body import BodyModel, anny_model
from ppacap.sim.path import ActorPath, Scenario
from ppacap.sim.render import render


def render_only_ms(frames: int = 60) -> float:
    spec = CameraPreset.D435.spec()
    body = BodyModel()
    actor = Actor(ActorPath.build(Scenario.LINE, duration_s=5.0, leg_length_m=body.leg_length_m), body)
    rays = spec.rays_camera()
    poses = actor.frames([int(i * 1e9 / 15) for i in range(frames)])
    start = time.perf_counter()
    for frame in poses:
        centre = frame.world_from_actor[:3, 3]
        eye = centre + np.array([-4.0, 0.0, 2.0])
        render(
            spec,
            make_transform(look_at_rotation(eye, centre + [0, 0, 1.0]), eye),
            frame.vertices_m,
            body.triangles,
            body.vertex_colors,
            rays_camera=rays,
        )
    return (time.perf_counter() - start) / frames * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=30.0)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    start = time.perf_counter()
    anny_model()
    load_s = time.perf_counter() - start
    factors, with_setup, frame_ms = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for repeat in range(args.repeats):
            start = time.perf_counter()
            summary = run_flight(
                FlightParams(camera=SimCameraConfig(duration_s=args.duration), seed=repeat, plan=LivePlanParams(planner=FlyPlanner.FOLLOW)),
                Path(tmp) / "flight.mcap",
            )
            with_setup.append(summary.flight_s / (time.perf_counter() - start))
            factors.append(summary.realtime_factor)
            frame_ms.append(summary.wall_s / summary.frames * 1000)
    figures = [
        ("sim.d435_realtime_factor", statistics.median(factors), "x real time"),
        ("sim.d435_realtime_factor_with_setup", statistics.median(with_setup), "x real time"),
        ("sim.d435_wall_per_frame", statistics.median(frame_ms), "ms"),
        ("sim.baseline_render_only_per_frame", render_only_ms(), "ms"),
        ("sim.model_load", load_s, "s"),
    ]
    for name, value, unit in figures:
        print(json.dumps({"bench": name, "value": round(value, 3), "unit": unit}))


if __name__ == "__main__":
    main()
