"""Per-frame latency of localize + heading + track, as the live loop runs them.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}. The detections come
from the truth detector on the example flight (examples/data/flight.mcap); the three stages'
processors are fed its frames in process, decoded messages in, messages out, as in the live loop.
``perception-per-frame`` is the median over --repeats passes of the three processors' time
per frame; the baseline in the same run, ``perception-math-per-frame``, calls the same
functions directly (ground point, features, MLP, filter step), without the stages' frame
grouping and message passing.

    python benchmarks/perception.py [--repeats 20]
"""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.messages import Message
from ppacap.messages.foxglove import CameraCalibration
from ppacap.messages.ppacap import ActorObservation, Detection, YawSource
from ppacap.perception.heading import HeadingModel, bearing, features
from ppacap.perception.localize import localize_box
from ppacap.perception.track import Tracker, TrackParams
from ppacap.pipeline.cache import CacheStore
from ppacap.pipeline.frames import FrameGrouper, world_from_camera
from ppacap.pipeline.runner import run_stage
from ppacap.pipeline.stage import Envelope
from ppacap.stages.perception import DETECT, HEADING, LOCALIZE, TRACK, DetectParams, HeadingParams, LocalizeParams

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "data" / "flight.mcap"


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(value, 4), "unit": unit}))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as directory:
        detections = Path(directory) / "det.mcap"
        run_stage(DETECT, DetectParams(), [EXAMPLE], detections, cache=CacheStore(Path(directory) / "c"))
        wanted = [topics.DETECTION, topics.CALIBRATION, topics.TF, topics.DRONE_STATE]
        envelopes = [
            Envelope.of(raw.topic, raw.decode_as(Message), raw.log_time_ns)
            for path in (EXAMPLE, detections)
            for raw in ArtifactReader(path).messages(wanted)
        ]
    envelopes.sort(key=lambda e: e.stamp_ns)
    grouper, frames = FrameGrouper(), []
    for envelope in envelopes:
        done = grouper.add(envelope)
        frames += [done] if done is not None else []
    last = grouper.flush()
    frames += [last] if last is not None else []
    model = HeadingModel.load()

    staged, plain = [], []
    for _ in range(args.repeats):
        localize, heading, track = LOCALIZE.processor(LocalizeParams()), HEADING.processor(HeadingParams()), TRACK.processor(TrackParams())
        start = time.perf_counter()
        for envelope in envelopes:
            observed = list(localize.process(envelope))
            headed = [h for e in (envelope, *observed) for h in heading.process(e)]
            for e in (envelope, *headed):
                track.process(e)
        for e in localize.finish():
            for h in heading.process(e):
                track.process(h)
        for h in heading.finish():
            track.process(h)
        track.finish()
        staged.append((time.perf_counter() - start) / len(frames))

        tracker = Tracker(TrackParams())
        start = time.perf_counter()
        for frame in frames:
            detection = frame.get(topics.DETECTION, Detection)
            calibration = frame.get(topics.CALIBRATION, CameraCalibration)
            pose = world_from_camera(frame)
            if detection is None or calibration is None or pose is None:
                continue
            k = np.asarray(calibration.K).reshape(3, 3)
            found = localize_box(detection.bbox, k, pose, pixel_sigma_px=2.0, depth_offset_m=0.1, floor_sigma_m=0.1)
            if found is None:
                continue
            xy, covariance = found
            x = features(detection.keypoints, detection.bbox, image_size=(calibration.width, calibration.height))
            if x is None:
                continue
            yaw = bearing(pose[:3, 3], xy) + float(model.relative_heading(x[None])[0])
            observation = ActorObservation(
                stamp_ns=frame.stamp_ns, x_m=float(xy[0]), y_m=float(xy[1]), covariance_xy_m2=covariance.ravel().tolist(),
                yaw_rad=yaw, yaw_variance_rad2=0.1, yaw_source=YawSource.MLP,
            )  # fmt: skip
            tracker.step(frame.stamp_ns, observation)
        plain.append((time.perf_counter() - start) / len(frames))
    emit("perception-per-frame", 1000 * statistics.median(staged), "ms")
    emit("perception-math-per-frame", 1000 * statistics.median(plain), "ms")


if __name__ == "__main__":
    main()
