"""Whole-body model speed and accuracy on simulated flights: the fused model against the plain anny fit.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}, NAME being
canonical-<scenario>-<body>-<figure>.

For each flight (simulated here: --scenarios x --bodies, --duration s at d435 640x480 with the
ppa-cuboid planner, or given with --flight), the body is fitted (``fit_flight``), every frame's
coloured actor cloud is made as the reconstruct stage makes it (ground alignment, the mixed-pixel
filter) and streamed into ``fuse_canonical``. Then the plain fit and the fused model are posed at
every --every-th frame and scored against the true mesh at that frame as ``ppacap eval flight``
scores points (TruthScorer): Chamfer distance (mm, mean of both directions) and prism coverage
(%) of --samples points sampled on each surface, and the mean per-vertex distance to the truth
(mm; model and truth share anny's topology), over all vertices and over those the fusion saw,
and the mean distance of the seen vertices to the true surface (mm; its samples' nearest).
Baseline in the same run: the true mesh sampled alike (the coverage a perfect surface reaches
with that many samples). Time per recorded frame: the fit, making the clouds (decoding,
back-projection) and the fusion itself. --figures DIR writes the four-view PNG of the fused
model and of the per-vertex distance to the truth at the middle scored frame.

    python benchmarks/canonical.py [--scenarios circle] [--bodies average] [--duration 10] [--figures DIR]
    python benchmarks/canonical.py --flight f.mcap
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from ppacap.artifacts.container import ArtifactReader
from ppacap.bodyfit.canonical import CanonicalModel, CanonicalParams, four_view_figure, fuse_canonical
from ppacap.bodyfit.fit import BodyFit, BodyFitParams, fit_flight, posed_vertices
from ppacap.evaluation.scoring import TruthScorer
from ppacap.geometry.metrics import PrismIndex, surface_samples
from ppacap.live.config import BodyParams, FlightParams, SimCameraConfig
from ppacap.live.flight import run_flight
from ppacap.pipeline.frames import FrameGrouper
from ppacap.pipeline.stage import Envelope
from ppacap.reconstruction.fusion import FrameCloud, ReconstructParams
from ppacap.sim.actor import regenerate
from ppacap.sim.body import NAMED_SHAPES
from ppacap.stages.reconstruct import RECONSTRUCT, ReconstructProcessor


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(value, 3), "unit": unit}), flush=True)


class TimedClouds:
    """The flight's actor clouds as the reconstruct stage makes them, streamed, with the time spent making them."""

    def __init__(self, flight: Path) -> None:
        self.flight = flight
        self.seconds = 0.0
        self.count = 0

    def __iter__(self) -> Iterator[FrameCloud]:
        processor = ReconstructProcessor(ReconstructParams())
        grouper = FrameGrouper()
        start = time.perf_counter()
        for raw in ArtifactReader(self.flight).messages(list(RECONSTRUCT.input_topics)):
            frame = grouper.add(Envelope.from_raw(raw))
            cloud = processor._cloud(frame) if frame is not None else None
            if cloud is not None:
                self.seconds += time.perf_counter() - start
                self.count += 1
                yield cloud
                start = time.perf_counter()
        frame = grouper.flush()
        cloud = processor._cloud(frame) if frame is not None else None
        self.seconds += time.perf_counter() - start
        if cloud is not None:
            self.count += 1
            yield cloud


def score(scorer: TruthScorer, stamp: int, vertices: np.ndarray, triangles: np.ndarray, seen: np.ndarray, samples: int) -> dict:
    from scipy.spatial import cKDTree

    scored = scorer.score("model", stamp, surface_samples(vertices, triangles, samples, seed=0))
    true_vertices, true_triangles = regenerate(scorer._truths[stamp])
    error = np.linalg.norm(vertices - true_vertices, axis=1)
    surface, _ = cKDTree(surface_samples(true_vertices, true_triangles, samples, seed=2)).query(vertices[seen])
    return {
        "surface-seen": 1000 * float(surface.mean()),
        "chamfer": scored.chamfer_mm,
        "coverage": 100 * scored.coverage,
        "vertex": 1000 * float(error.mean()),
        "vertex-seen": 1000 * float(error[seen].mean()),
    }


def bench(label: str, flight: Path, params: BodyFitParams, every: int, samples: int, figures: Path | None) -> None:
    start = time.perf_counter()
    fit: BodyFit = fit_flight(flight, params)
    fit_s = time.perf_counter() - start
    clouds = TimedClouds(flight)
    start = time.perf_counter()
    model: CanonicalModel = fuse_canonical(clouds, fit, CanonicalParams())
    fuse_s = time.perf_counter() - start - clouds.seconds
    frames = len(fit.poses)
    scorer = TruthScorer.from_flight(flight)
    triangles = model.triangles
    stamps = [p.stamp_ns for p in fit.poses][::every]
    poses = [fit.pose_at(s) for s in stamps]
    rows: dict[str, list[dict]] = {"fit": [], "fused": [], "truth": []}
    seen = model.seen
    for stamp, plain, fused in zip(stamps, posed_vertices(fit, stamps), model.posed_vertices(poses), strict=True):
        rows["fit"].append(score(scorer, stamp, plain, triangles, seen, samples))
        rows["fused"].append(score(scorer, stamp, fused, triangles, seen, samples))
        true_vertices, true_triangles = regenerate(scorer._truths[stamp])
        covered = PrismIndex(true_vertices, true_triangles).counts(surface_samples(true_vertices, true_triangles, samples, seed=1)) > 0
        rows["truth"].append({"coverage": 100 * float(covered.mean())})
    for kind in ("fit", "fused"):
        for key in ("chamfer", "coverage", "vertex", "vertex-seen", "surface-seen"):
            unit = "%" if key == "coverage" else "mm"
            emit(f"canonical-{label}-{kind}-{key}", statistics.mean(r[key] for r in rows[kind]), unit)
    emit(f"canonical-{label}-true-mesh-coverage", statistics.mean(r["coverage"] for r in rows["truth"]), "%")
    emit(f"canonical-{label}-seen-vertices", 100 * float(seen.mean()), "%")
    emit(f"canonical-{label}-offset-rms", 1000 * float(np.sqrt(np.mean(model.offsets_m[seen] ** 2))), "mm")
    emit(f"canonical-{label}-frames", frames, "frames")
    emit(f"canonical-{label}-fused-frames", model.frames, "frames")
    emit(f"canonical-{label}-fit-time-per-frame", 1000 * fit_s / frames, "ms")
    emit(f"canonical-{label}-clouds-time-per-frame", 1000 * clouds.seconds / max(clouds.count, 1), "ms")
    emit(f"canonical-{label}-fusion-time-per-frame", 1000 * fuse_s / max(model.frames, 1), "ms")
    emit(f"canonical-{label}-load", os.getloadavg()[0], "1")
    if figures is not None:
        four_view_figure(
            model.rest_vertices(), triangles, figures / f"{label}-model.png", colors=model.colors,
            title=f"whole-body model, {label}: {model.frames} frames fused",
        )  # fmt: skip
        middle = stamps[len(stamps) // 2]
        fused = model.posed_vertices([fit.pose_at(middle)])[0]
        true_vertices, _ = regenerate(scorer._truths[middle])
        distance_mm = 1000 * np.linalg.norm(fused - true_vertices, axis=1)
        standing = model.rest_vertices()
        four_view_figure(
            standing, triangles, figures / f"{label}-distance.png", values=distance_mm, value_label="distance to its true position (mm)",
            title=f"whole-body model, {label}: each vertex's distance to its true position at {middle / 1e9:.1f} s",
        )  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flight", type=Path, action="append", help="a recorded simulated flight (repeat); default: simulate")
    parser.add_argument("--scenarios", nargs="+", default=["circle"])
    parser.add_argument("--bodies", nargs="+", default=["average"], choices=list(NAMED_SHAPES))
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per simulated flight")
    parser.add_argument("--every", type=int, default=10, help="score every n-th frame")
    parser.add_argument("--samples", type=int, default=800_000, help="points sampled on each surface (about 1 per 2 mm^2)")
    parser.add_argument("--figures", type=Path, help="write the four-view PNGs here")
    parser.add_argument("--params", type=json.loads, default={}, help="BodyFitParams fields as JSON")
    args = parser.parse_args()
    params = BodyFitParams(**args.params)
    if args.flight:
        for flight in args.flight:
            bench(flight.stem, flight, params, args.every, args.samples, args.figures)
        return
    with tempfile.TemporaryDirectory() as directory:
        for scenario in args.scenarios:
            for body in args.bodies:
                flight = Path(directory) / f"{scenario}-{body}.mcap"
                camera = SimCameraConfig(
                    duration_s=args.duration, scenario=scenario, mesh_rate_hz=0.0, body=BodyParams.of(NAMED_SHAPES[body])
                )
                run_flight(FlightParams(camera=camera), flight)
                bench(f"{scenario}-{body}", flight, params, args.every, args.samples, args.figures)


if __name__ == "__main__":
    main()
