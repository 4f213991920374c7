"""Time per call of the shipped BlazePose ONNX models on onnxruntime (CPU, 2 threads).

Prints one JSON object per figure: {"bench": NAME, "value": V, "unit": U}. Each model runs on the
reference inputs of tests/data/blazepose/reference.npz (a photo, noise, a simulator render), the
median over --repeats calls after one warm-up, with ``session.intra_op.allow_spinning`` 0 (how a
caller sharing the cores with the live loop should run them) and, as the baseline in the same
run, onnxruntime's default of spinning threads.

    python benchmarks/blazepose_models.py [--repeats 20]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from importlib import resources
from pathlib import Path

import numpy as np
import onnxruntime

REFERENCE = Path(__file__).resolve().parents[1] / "tests" / "data" / "blazepose" / "reference.npz"
THREADS = 2


def emit(name: str, value: float, unit: str) -> None:
    print(json.dumps({"bench": name, "value": round(value, 4), "unit": unit}))


def session(model: str, *, spinning: bool) -> onnxruntime.InferenceSession:
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = THREADS
    options.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
    path = resources.files("ppacap") / "data" / "blazepose" / model
    return onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])


def median_call_ms(model: onnxruntime.InferenceSession, images: np.ndarray, repeats: int) -> float:
    """Median wall time of one call, cycling through the images."""
    model.run(None, {"input_1": images[:1]})
    times = []
    for index in range(repeats):
        started = time.perf_counter()
        model.run(None, {"input_1": images[index % len(images)][None]})
        times.append(time.perf_counter() - started)
    return 1e3 * statistics.median(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=20)
    args = parser.parse_args()
    with np.load(REFERENCE) as reference:
        detector_images = (reference["detector_input"].astype(np.float32) / 127.5 - 1.0).astype(np.float32)
        landmark_images = reference["landmark_input"].astype(np.float32) / np.float32(255.0)
    for model, name, images in (
        ("pose_detection.onnx", "detector", detector_images),
        ("pose_landmark_full.onnx", "landmark", landmark_images),
    ):
        for spinning, suffix in ((False, ""), (True, "-spinning")):
            emit(f"blazepose-{name}-call{suffix}", median_call_ms(session(model, spinning=spinning), images, args.repeats), "ms")


if __name__ == "__main__":
    main()
