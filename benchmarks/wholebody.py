"""Whole-body model quality on simulated flights: the windows, the plain anny fit and the fused model.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}, NAME being
wholebody-<scenario>-<body>-<poses>-<source>-<figure>, <poses> ``exact`` or ``perturbed``
(--noise-m and --noise-deg per frame, seeded) and <source> one of ``ppacap eval flight``'s:
window (the reconstruction's windows), body-fit (the plain anny fit), body (the fused model) and
body-seen (the fused model's parts ever seen). Figures: mean coverage (%) and Chamfer distance (mm)
over the scored instants, exactly as ``ppacap eval flight FLIGHT RECON`` computes them; and the
reconstruct stage's wall time (s) with and without the whole-body model in the same run.

Each flight is --duration s at d435 with the ppa-cuboid planner, seed 0, the simulator's default
surface detail on the actor, and the body fit always starts from the average shape.
Flights and reconstructions are kept in --work, so a rerun scores again without flying (and,
with --reuse, without reconstructing).

    python benchmarks/wholebody.py [--scenarios line circle] [--bodies average] [--duration 30] [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

from ppacap.bodyfit.wholebody import BodyOutput, WholeBodyParams, read_whole_body
from ppacap.evaluation.scoring import TruthScorer, score_whole_body, score_windows
from ppacap.geometry.camera import CameraPreset
from ppacap.live.config import BodyParams, FlightParams, SimCameraConfig
from ppacap.live.flight import run_flight
from ppacap.pipeline.cache import CacheStore
from ppacap.pipeline.runner import CachePolicy, run_stage
from ppacap.sim.body import NAMED_SHAPES
from ppacap.sim.path import Scenario
from ppacap.stages.reconstruct import RECONSTRUCT, ReconstructStageParams


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(value, 3), "unit": unit}), flush=True)


def reconstruct(flight: Path, out: Path, params: ReconstructStageParams, cache: CacheStore) -> float:
    start = time.perf_counter()
    run_stage(RECONSTRUCT, params, [flight], out, cache=cache, policy=CachePolicy.FORCE)
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=[s.value for s in Scenario], choices=[s.value for s in Scenario])
    parser.add_argument("--bodies", nargs="+", default=list(NAMED_SHAPES), choices=list(NAMED_SHAPES))
    parser.add_argument("--duration", type=float, default=30.0, help="seconds per flight")
    parser.add_argument("--noise-m", type=float, default=0.03, help="camera position perturbation per frame (perturbed case)")
    parser.add_argument("--noise-deg", type=float, default=2.0, help="camera orientation perturbation per frame (perturbed case)")
    parser.add_argument("--instants", type=int, default=15, help="instants the whole-body model is scored at")
    parser.add_argument("--work", type=Path, default=Path("/tmp/ppacap-wholebody"), help="where flights and reconstructions are kept")
    parser.add_argument("--window-every", type=int, default=1, help="score every n-th window (scoring each regenerates the truth)")
    parser.add_argument(
        "--perturbed-bodies", nargs="*", default=list(NAMED_SHAPES), choices=list(NAMED_SHAPES), help="bodies also flown perturbed"
    )
    parser.add_argument("--reuse", action="store_true", help="score reconstructions already in --work instead of reconstructing")
    parser.add_argument("--baseline", action="store_true", help="also time reconstruct without the whole-body model")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    cache = CacheStore(args.work / "cache")
    for scenario in args.scenarios:
        for body in args.bodies:
            label = f"{scenario}-{body}"
            flight = args.work / f"{label}-{args.duration:g}s.mcap"
            if not flight.exists():
                camera = SimCameraConfig(duration_s=args.duration, scenario=scenario, body=BodyParams.of(NAMED_SHAPES[body]))
                run_flight(FlightParams(camera=camera, camera_preset=CameraPreset.D435, seed=0), flight)
            if args.baseline:
                windows_only = ReconstructStageParams(body=WholeBodyParams(model=BodyOutput.NONE))
                emit(
                    f"wholebody-{label}-reconstruct-windows-only", reconstruct(flight, args.work / "windows.mcap", windows_only, cache), "s"
                )
            scorer = TruthScorer.from_flight(flight)
            cases: list[tuple[str, dict[str, float]]] = [("exact", {})]
            if body in args.perturbed_bodies:
                cases.append(("perturbed", {"pose_noise_m": args.noise_m, "pose_noise_deg": args.noise_deg}))
            for poses, noise in cases:
                recon = flight.with_name(f"{flight.stem}-{poses}-recon.mcap")
                if not (args.reuse and recon.exists()):
                    emit(f"wholebody-{label}-{poses}-reconstruct", reconstruct(flight, recon, ReconstructStageParams(**noise), cache), "s")
                scores = score_windows(recon, scorer, every_n=args.window_every)
                whole = read_whole_body(recon)
                scores += [] if whole is None else score_whole_body(whole, scorer, instants=args.instants).scores
                for source in ("window", "body-fit", "body", "body-seen"):
                    chosen = [s for s in scores if s.source == source]
                    if chosen:
                        emit(f"wholebody-{label}-{poses}-{source}-coverage", 100 * statistics.mean(s.coverage for s in chosen), "%")
                        emit(f"wholebody-{label}-{poses}-{source}-chamfer", statistics.mean(s.chamfer_mm for s in chosen), "mm")


if __name__ == "__main__":
    main()
