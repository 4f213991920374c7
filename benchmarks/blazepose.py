"""The pose detector (ppacap.perception.blazepose) on the simulator's renders: accuracy and time per call.

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}. Accuracy: the walking
actor seen from --views sides at 4, 6 and 8 m (D435, 640 x 480, camera 2 m up), each view detected
afresh (no tracking, no prior): the fraction found, and by the full-frame detector, the median over
views of the median distance between the 17 COCO keypoints and the projected true joints, the
median IoU of the box with the mask's, and the views whose left and right came out swapped. Time:
the median of --repeats calls per path on 2 threads, the cases interleaved so that the machine's
load falls on all alike; the baseline in the same run is the landmark model's bare call (the
tracking path's model time).

    python benchmarks/blazepose.py [--views 24] [--repeats 20]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np

from ppacap.geometry.camera import CameraPreset
from ppacap.messages.ppacap import BoundingBox
from ppacap.perception.blazepose import LANDMARK_SIZE, BlazePose, PosePath
from ppacap.perception.detect import box_from_mask
from ppacap.perception.yolo import iou
from ppacap.sim.body import body_model
from ppacap.sim.views import actor_views

LEFT_RIGHT = [0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15]
"""COCO-17 with each left keypoint exchanged for its right one."""


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(value, 4), "unit": unit}))


def accuracy(model: BlazePose, views: int) -> None:
    spec, body = CameraPreset.D435.spec(), body_model()
    for distance_m in (4.0, 6.0, 8.0):
        errors, overlaps, swapped, heights, full_frame = [], [], 0, [], 0
        rendered = actor_views(spec, body, distance_m=distance_m, count=views)
        for view in rendered:
            truth = box_from_mask(view.mask)
            assert truth is not None, "every view shows the actor"
            heights.append(truth.y_max_px - truth.y_min_px)
            model.reset()
            found = model.detect(view.color)
            if found is None:
                continue
            full_frame += found.path is PosePath.DETECTOR
            points = np.array([[k.x_px, k.y_px] for k in found.keypoints])
            errors.append(float(np.median(np.linalg.norm(points - view.keypoints_px, axis=1))))
            overlaps.append(iou(found.box, truth))
            body_joints = slice(5, 17)
            straight = np.linalg.norm(points[body_joints] - view.keypoints_px[body_joints], axis=1).mean()
            exchanged = np.linalg.norm(points[LEFT_RIGHT][body_joints] - view.keypoints_px[body_joints], axis=1).mean()
            swapped += bool(exchanged < straight)
        name = f"pose at {distance_m:g} m"
        emit(f"{name}: actor height", statistics.median(heights), "px")
        emit(f"{name}: found", len(errors) / len(rendered), "fraction")
        emit(f"{name}: found by the full-frame detector (the rest on tiles)", full_frame / len(rendered), "fraction")
        if errors:
            emit(f"{name}: median keypoint error", statistics.median(errors), "px")
            emit(f"{name}: median box IoU with the mask's", statistics.median(overlaps), "IoU")
            emit(f"{name}: left and right swapped", swapped / len(errors), "fraction")


def timing(model: BlazePose, repeats: int) -> None:
    spec, body = CameraPreset.D435.spec(), body_model()
    near = next(v for v in actor_views(spec, body, distance_m=4.0, count=8) if _path(model, v.color) is PosePath.DETECTOR)
    far = actor_views(spec, body, distance_m=8.0, count=1)[0]
    far_box = box_from_mask(far.mask)
    noise = np.random.default_rng(0).integers(0, 256, (spec.height_px, spec.width_px, 3), dtype=np.uint8)
    crop = np.random.default_rng(1).random((1, LANDMARK_SIZE, LANDMARK_SIZE, 3), dtype=np.float32)

    def tracking() -> None:
        model.detect(near.color)

    def fresh(image: np.ndarray, prior: BoundingBox | None = None) -> None:
        model.reset()
        model.detect(image, prior=prior)

    cases = {
        "landmark model alone (baseline)": lambda: model.landmark.run(crop),
        "tracking (4 m)": tracking,
        "full-frame detector (4 m)": lambda: fresh(near.color),
        "prior (8 m)": lambda: fresh(far.color, far_box),
        "tiles (8 m, no prior)": lambda: fresh(far.color),
        "no person (full frame and tiles)": lambda: fresh(noise),
    }
    times: dict[str, list[float]] = {name: [] for name in cases}
    for _ in range(repeats):
        for name, case in cases.items():
            if name.startswith("tracking"):
                fresh(near.color)  # the previous frame, untimed
            started = time.perf_counter()
            case()
            times[name].append(time.perf_counter() - started)
    for name, spent in times.items():
        emit(f"pose time per call: {name}", 1e3 * statistics.median(spent), "ms")


def _path(model: BlazePose, image: np.ndarray) -> PosePath | None:
    model.reset()
    found = model.detect(image)
    return None if found is None else found.path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--views", type=int, default=24, help="sides per distance")
    parser.add_argument("--repeats", type=int, default=20, help="timed calls per path")
    args = parser.parse_args()
    model = BlazePose(threads=2)
    accuracy(model, args.views)
    timing(model, args.repeats)


if __name__ == "__main__":
    main()
