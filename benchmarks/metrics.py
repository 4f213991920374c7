"""Coverage and Chamfer distance timings against their brute-force references.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}. The case is the
paper's: one view of a 27,420-triangle actor (the standing anny body) against 20,000 observed
points (an exact-depth render by the paper's 1920x1080 camera). ``coverage-fast`` builds the
grid index and counts (median of --repeats); ``coverage-brute-force`` tests every
(point, triangle) pair with vectorized numpy, on every --subset-th triangle and scaled up
(--subset 1: all of them); ``coverage-identical`` is 1 when both give the same counts on the
triangles both ran. Chamfer: scipy's k-d tree against an exhaustive nearest-neighbour search.

    python benchmarks/metrics.py [--repeats 5] [--subset 10]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from ppacap.evaluation.experiments import world
from ppacap.geometry.camera import CameraPreset
from ppacap.geometry.metrics import PrismIndex, chamfer_mm, prism_counts_brute_force, surface_samples

POINTS = 20_000


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(value, 4), "unit": unit}), flush=True)


def brute_chamfer_mm(a: np.ndarray, b: np.ndarray, chunk: int = 2000) -> float:
    def mean_nearest(x: np.ndarray, y: np.ndarray) -> float:
        best = [np.sqrt(((x[i : i + chunk, None, :] - y[None]) ** 2).sum(-1).min(1)) for i in range(0, len(x), chunk)]
        return float(np.concatenate(best).mean())

    return 500.0 * (mean_nearest(a, b) + mean_nearest(b, a))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--subset", type=int, default=10, help="brute force on every n-th triangle, scaled up")
    args = parser.parse_args()
    w = world(CameraPreset.PAPER)
    eye = w.pose.look_at_m + np.array([3.0, 1.5, 1.0])
    points, _ = w.observe(eye, w.pose.look_at_m)
    points = points[np.random.default_rng(0).permutation(len(points))[:POINTS]]
    emit("metrics-triangles", len(w.triangles), "count")
    emit("metrics-points", len(points), "count")

    fast = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        counts = PrismIndex(w.vertices_m, w.triangles).counts(points)
        fast.append(time.perf_counter() - start)
    subset = np.arange(0, len(w.triangles), args.subset)
    start = time.perf_counter()
    brute = prism_counts_brute_force(w.vertices_m, w.triangles[subset], points)
    brute_s = (time.perf_counter() - start) * len(w.triangles) / len(subset)
    emit("coverage-fast", 1000 * statistics.median(fast), "ms")
    emit("coverage-brute-force", brute_s, "s")
    emit("coverage-speedup", brute_s / statistics.median(fast), "x")
    emit("coverage-identical", float(np.array_equal(brute, PrismIndex(w.vertices_m, w.triangles[subset]).counts(points))), "bool")
    emit("coverage", 100 * float((counts > 0).mean()), "%")

    reference = surface_samples(w.vertices_m, w.triangles, POINTS, seed=0)
    kd = []
    for _ in range(args.repeats):
        start = time.perf_counter()
        value = chamfer_mm(points, reference)
        kd.append(time.perf_counter() - start)
    start = time.perf_counter()
    exhaustive = brute_chamfer_mm(points, reference)
    exhaustive_s = time.perf_counter() - start
    emit("chamfer-fast", 1000 * statistics.median(kd), "ms")
    emit("chamfer-brute-force", 1000 * exhaustive_s, "ms")
    emit("chamfer-speedup", exhaustive_s / statistics.median(kd), "x")
    emit("chamfer-identical", float(abs(value - exhaustive) < 1e-9 * max(1.0, value)), "bool")


if __name__ == "__main__":
    main()
