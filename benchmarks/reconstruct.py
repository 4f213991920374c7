"""Reconstruction speed on a 30 s flight and quality with exact and perturbed camera poses.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}.

Speed: a simulated 30 s flight at 15 Hz, 640x480 (the d435 preset, the default ppa-cuboid
planner, so the flight records the track the whole-body model starts from), reconstructed by the
reconstruct stage (cache bypassed): windows of 3 frames and the whole-body model
(reconstruct-30s-flight), and in the same run the windows alone (-windows-only; the whole-body
model's time is the difference) and the windows without registration (-no-registration:
back-projection, merging and downsampling only). The stage's progress lines (windows, then the
fit's iterations and the fusion's frames) go to stderr.

Quality: the mean over the first --quality-windows windows of the Chamfer distance (mm, mean of
both directions; forward alone in *-forward) and the coverage (%) of each window's cloud
against the true actor at the window's time, for the four cases: recorded poses exact or
perturbed (--noise-m, --noise-deg per frame, seeded), and registration none or colored-icp.

    python benchmarks/reconstruct.py [--flight FILE] [--quality-windows 30]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.evaluation.scoring import TruthScorer, score_windows
from ppacap.geometry.camera import CameraPreset
from ppacap.live.config import FlightParams, SimCameraConfig
from ppacap.live.flight import run_flight
from ppacap.pipeline.cache import CacheStore
from ppacap.pipeline.runner import CachePolicy, run_stage
from ppacap.progress import Progress
from ppacap.reconstruction.fusion import Registration
from ppacap.stages.reconstruct import RECONSTRUCT, ReconstructStageParams
from ppacap.stages.trim import TRIM, TrimParams


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(value, 3), "unit": unit}), flush=True)


def reconstruct(flight: Path, out: Path, cache: CacheStore, **params) -> float:
    start = time.perf_counter()
    run_stage(RECONSTRUCT, ReconstructStageParams(**params), [flight], out, cache=cache, policy=CachePolicy.FORCE, on_progress=_progress)
    return time.perf_counter() - start


def _progress(progress: Progress) -> None:
    """The stage's progress on stderr, at most one line per 100 units of each phase (the JSON figures stay on stdout)."""
    if progress.done % 100 == 0 or progress.done == progress.total:
        phase = f" ({progress.phase})" if progress.phase else ""
        print(f"reconstruct{phase}: {progress.done}/{progress.total or '?'} {progress.unit}", file=sys.stderr, flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flight", type=Path, help="a recorded simulated flight (default: simulate 30 s at d435)")
    parser.add_argument("--quality-windows", type=int, default=30, help="windows scored per quality case (0: speed only)")
    parser.add_argument("--noise-m", type=float, default=0.03)
    parser.add_argument("--noise-deg", type=float, default=2.0)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as directory:
        work = Path(directory)
        cache = CacheStore(work / "cache")
        flight = args.flight
        if flight is None:
            flight = work / "flight.mcap"
            run_flight(
                FlightParams(
                    camera=SimCameraConfig(duration_s=30.0),
                    camera_preset=CameraPreset.D435,
                    seed=0,
                ),
                flight,
            )
        frames = sum(1 for _ in ArtifactReader(flight).messages([topics.DEPTH]))
        emit("reconstruct-flight-frames", frames, "frames")
        seconds = reconstruct(flight, work / "recon.mcap", cache)
        windows = sum(1 for _ in ArtifactReader(work / "recon.mcap").messages([topics.RECON_CLOUD]))
        emit("reconstruct-30s-flight", seconds, "s")
        emit("reconstruct-per-window", 1000 * seconds / max(windows, 1), "ms")
        windows_only = {"body": {"model": "none"}}
        alone = reconstruct(flight, work / "windows.mcap", cache, **windows_only)
        emit("reconstruct-30s-flight-windows-only", alone, "s")
        emit("reconstruct-30s-flight-whole-body-model", seconds - alone, "s")
        emit(
            "reconstruct-30s-flight-no-registration",
            reconstruct(flight, work / "plain.mcap", cache, registration=Registration.NONE, **windows_only),
            "s",
        )

        if args.quality_windows == 0:
            return
        # Quality on the first windows only: scoring regenerates the true mesh of every window.
        end_s = args.quality_windows * 3 / 15.0
        short = work / "short.mcap"
        run_stage(TRIM, TrimParams(end_s=end_s), [flight], short, cache=cache)
        scorer = TruthScorer.from_flight(short)
        for poses, noise in (("exact", {}), ("perturbed", {"pose_noise_m": args.noise_m, "pose_noise_deg": args.noise_deg})):
            for registration in Registration:
                out = work / f"{poses}-{registration.value}.mcap"
                reconstruct(short, out, cache, registration=registration, body={"model": "none"}, **noise)
                scores = score_windows(out, scorer)
                name = f"{poses}-{registration.value}"
                emit(f"cd-{name}", statistics.mean(s.chamfer_mm for s in scores), "mm")
                emit(f"cd-{name}-forward", statistics.mean(s.chamfer_forward_mm for s in scores), "mm")
                emit(f"coverage-{name}", 100 * statistics.mean(s.coverage for s in scores), "%")


if __name__ == "__main__":
    main()
