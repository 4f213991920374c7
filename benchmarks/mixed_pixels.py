"""The mixed-pixel filter's effect on each frame's actor points of recorded simulated flights.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}, NAME being
mixed-pixels-<flight>-<figure>.

Every --every-th frame's actor points, as the reconstruct stage back-projects them (its
``ReconstructProcessor``) by the recorded camera pose (exact in simulation; ground alignment
off, so only the depth processing differs), with the filter on (--sigmas) and off (0, the plain
average of the mask's pixels, the baseline of the same run): points, the share of actor pixels
dropped, the points farther than 5 and 8 cm from the true surface at the frame's time
(100,000 samples of it), the stray points the filter is for, and the median time of a frame's
decoding and back-projection (the filter's cost is the difference). Window coverage and Chamfer
distance come from ``ppacap reconstruct`` then ``ppacap eval flight``, with
``--mixed-pixel-sigmas 0`` for the baseline.

    python benchmarks/mixed_pixels.py --flight f.mcap [--flight g.mcap] [--every 1] [--sigmas 3]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.geometry.metrics import surface_samples
from ppacap.messages.ppacap import ActorTruth
from ppacap.pipeline.frames import FrameGrouper
from ppacap.pipeline.stage import Envelope
from ppacap.reconstruction.fusion import GroundAlignment, ReconstructParams
from ppacap.sim.actor import regenerate_many
from ppacap.stages.reconstruct import RECONSTRUCT, ReconstructProcessor

SAMPLES = 100_000
STRAY_M = (0.05, 0.08)


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(float(value), 4), "unit": unit}), flush=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--flight", type=Path, action="append", required=True, help="a recorded simulated flight (repeat)")
    parser.add_argument("--every", type=int, default=1, help="use every n-th frame")
    parser.add_argument("--sigmas", type=float, default=ReconstructParams().mixed_pixel_sigmas, help="the filter's tolerance")
    args = parser.parse_args()
    for flight in args.flight:
        grouper, frames, recorded = FrameGrouper(), [], []
        for raw in ArtifactReader(flight).messages([*RECONSTRUCT.input_topics, topics.ACTOR_TRUTH]):
            done = grouper.add(Envelope.from_raw(raw))
            truth = None if done is None else done.get(topics.ACTOR_TRUTH, ActorTruth)
            if done is not None and truth is not None:
                frames.append(done)
                recorded.append(truth)
        frames, recorded = frames[:: args.every], recorded[:: args.every]
        truths = regenerate_many(recorded)
        surfaces = [cKDTree(surface_samples(t.vertices_m, t.triangles, SAMPLES, seed=0)) for t in truths]
        for sigmas, label in ((0.0, "off"), (args.sigmas, "on")):
            processor = ReconstructProcessor(ReconstructParams(mixed_pixel_sigmas=sigmas, ground=GroundAlignment.NONE))
            points, pixels, dropped, stray, seconds = 0, 0, 0, np.zeros(len(STRAY_M), dtype=int), []
            for frame, surface in zip(frames, surfaces, strict=True):
                start = time.perf_counter()
                cloud = processor._cloud(frame)
                seconds.append(time.perf_counter() - start)
                if cloud is None:
                    continue
                distance_m = surface.query(cloud.points_m)[0]
                points, pixels, dropped = points + len(distance_m), pixels + cloud.actor_pixels, dropped + cloud.mixed_pixels
                stray += [(distance_m > limit).sum() for limit in STRAY_M]
            name = f"mixed-pixels-{flight.stem}-{label}"
            emit(f"{name}-points", points, "points")
            emit(f"{name}-dropped", 100.0 * dropped / max(pixels, 1), "%")
            emit(f"{name}-time-per-frame", 1000 * statistics.median(seconds), "ms")
            for limit, count in zip(STRAY_M, stray, strict=True):
                emit(f"{name}-beyond-{round(limit * 100)}cm", count, "points")
                emit(f"{name}-beyond-{round(limit * 100)}cm-share", 100.0 * count / max(points, 1), "%")


if __name__ == "__main__":
    main()
