"""What the simulated actor's clothing and hair (sim.body.SurfaceDetail) cost: posing and building a body.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}, medians over --repeats
runs. The baseline in the same run is the bare anny body: posing a batch of POSE_BATCH walking
poses (the simulator's unit of work), per frame, and computing the offsets once per body.

    python benchmarks/surface_detail.py [--repeats 9]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from ppacap.sim.body import POSE_BATCH, BodyModel, SurfaceDetail, body_model
from ppacap.sim.gait import gait_pose


def pose_ms_per_frame(body: BodyModel, rotvecs: np.ndarray, repeats: int) -> float:
    """Median wall time of posing the batch, per frame."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        body.pose(rotvecs)
        times.append(time.perf_counter() - start)
    return statistics.median(times) / len(rotvecs) * 1000


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=9)
    args = parser.parse_args()
    bare = body_model()
    detail = SurfaceDetail()
    dressed = body_model(detail=detail)
    phases = np.linspace(0.0, 1.0, POSE_BATCH, endpoint=False)
    rotvecs = np.stack([gait_pose(float(p), stride_m=1.2, leg_m=bare.leg_length_m, stepping=False).rotvecs for p in phases])
    for body in (bare, dressed):  # warm-up
        body.pose(rotvecs)
    offsets_s = []
    for _ in range(max(3, args.repeats // 3)):
        start = time.perf_counter()
        detail.offsets(bare.rest_vertices, triangles=bare.triangles, dominant_bones=bare.dominant_bones)
        offsets_s.append(time.perf_counter() - start)
    figures = [
        ("surface_detail.baseline_pose_bare_per_frame", pose_ms_per_frame(bare, rotvecs, args.repeats), "ms"),
        ("surface_detail.pose_dressed_per_frame", pose_ms_per_frame(dressed, rotvecs, args.repeats), "ms"),
        ("surface_detail.offsets_per_body", statistics.median(offsets_s) * 1000, "ms"),
    ]
    for name, value, unit in figures:
        print(json.dumps({"bench": name, "value": round(value, 3), "unit": unit}))


if __name__ == "__main__":
    main()
