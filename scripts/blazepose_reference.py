"""Reference outputs of the ORIGINAL BlazePose TFLite models, for tests/test_blazepose_models.py.

Runs MediaPipe's ``pose_detection.tflite`` and ``pose_landmark_full.tflite`` (from the pinned wheel,
fetched and checked as scripts/convert_blazepose.py does) with a TFLite interpreter on three inputs
and stores the inputs (uint8, already at the models' 224x224 and 256x256) and the outputs in
``tests/data/blazepose/reference.npz``. The inputs: Grace Hopper's photo that matplotlib ships, a
seeded random image (8x8-pixel blocks, so it compresses), and a frame of ppacap's simulated actor
(examples/data/flight.mcap; the landmark model gets a crop around the actor's mask). Segmentation
and heatmaps are kept at every 4th row and column to keep the file small.

It needs a TFLite interpreter, which ppacap does not depend on; make it once in a throw-away
environment, with ppacap's few libraries that read recordings, and run it from the repository root:

    python3.11 -m venv /tmp/tflite-venv
    /tmp/tflite-venv/bin/pip install ai-edge-litert tflite onnx matplotlib opencv-python-headless \\
        mcap zstandard lz4 'pydantic>=2.14' pybase64 zlib-ng
    PYTHONPATH=. /tmp/tflite-venv/bin/python scripts/blazepose_reference.py
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import zipfile
from pathlib import Path

import cv2
import numpy as np
from ai_edge_litert.interpreter import Interpreter
from matplotlib import cbook

sys.path.insert(0, str(Path(__file__).resolve().parent))
from convert_blazepose import MODELS, WHEEL_FILE, WHEEL_SHA256, fetch_wheel, sha256

from ppacap.artifacts.container import read_messages
from ppacap.messages.foxglove import CompressedImage
from ppacap.messages.images import decode_color, decode_mask

REPO = Path(__file__).resolve().parent.parent
DEFAULT_OUT = REPO / "tests" / "data" / "blazepose" / "reference.npz"
FLIGHT = REPO / "examples" / "data" / "flight.mcap"
DETECTOR_SIDE_PX = 224
LANDMARK_SIDE_PX = 256
RANDOM_SEED = 16
MAP_STRIDE_PX = 4  # segmentation and heatmaps kept at every 4th row and column
CROP_SCALE = 1.25  # MediaPipe's crop around the person, as the landmark model expects it


def letterboxed(rgb: np.ndarray, side_px: int) -> np.ndarray:
    """The image scaled to fit a side_px square, centred, padded with black (as MediaPipe does)."""
    height, width = rgb.shape[:2]
    extent = max(height, width)
    top, left = (extent - height) // 2, (extent - width) // 2
    square = cv2.copyMakeBorder(rgb, top, extent - height - top, left, extent - width - left, cv2.BORDER_CONSTANT, value=0)
    return cv2.resize(square, (side_px, side_px), interpolation=cv2.INTER_AREA)


def crop_around(rgb: np.ndarray, mask: np.ndarray, side_px: int) -> np.ndarray:
    """A square crop around the mask's box, CROP_SCALE times its longer side, resized to side_px."""
    rows, cols = np.nonzero(mask)
    centre_y, centre_x = (rows.min() + rows.max() + 1) / 2, (cols.min() + cols.max() + 1) / 2
    half = CROP_SCALE * max(rows.max() + 1 - rows.min(), cols.max() + 1 - cols.min()) / 2
    source = np.float32([[centre_x - half, centre_y - half], [centre_x + half, centre_y - half], [centre_x - half, centre_y + half]])
    target = np.float32([[0, 0], [side_px, 0], [0, side_px]])
    return cv2.warpAffine(rgb, cv2.getAffineTransform(source, target), (side_px, side_px), flags=cv2.INTER_LINEAR)


def render_frame() -> tuple[np.ndarray, np.ndarray]:
    """The middle colour frame of the example flight and its actor mask."""
    colors, masks = [], []
    for raw in read_messages(FLIGHT, topics=["/camera/color", "/camera/mask"]):
        (colors if raw.topic == "/camera/color" else masks).append(raw.decode_as(CompressedImage))
    middle = len(colors) // 2
    return decode_color(colors[middle]), decode_mask(masks[middle])


def inputs() -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per input, the detector's (224x224) and the landmark model's (256x256) uint8 RGB image."""
    with cbook.get_sample_data("grace_hopper.jpg") as handle:
        photo = cv2.cvtColor(cv2.imdecode(np.frombuffer(handle.read(), np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    blocks = np.random.default_rng(RANDOM_SEED).integers(0, 256, (LANDMARK_SIDE_PX // 8, LANDMARK_SIDE_PX // 8, 3), dtype=np.uint8)
    noise = np.kron(blocks, np.ones((8, 8, 1), np.uint8))
    frame, mask = render_frame()
    return {
        "grace_hopper": (letterboxed(photo, DETECTOR_SIDE_PX), letterboxed(photo, LANDMARK_SIDE_PX)),
        "random": (noise[:DETECTOR_SIDE_PX, :DETECTOR_SIDE_PX], noise),
        "render": (letterboxed(frame, DETECTOR_SIDE_PX), crop_around(frame, mask, LANDMARK_SIDE_PX)),
    }


def run(model: bytes, image: np.ndarray) -> dict[str, np.ndarray]:
    """One TFLite inference; outputs by tensor name."""
    interpreter = Interpreter(model_content=model)
    interpreter.allocate_tensors()
    (tensor,) = interpreter.get_input_details()
    interpreter.set_tensor(tensor["index"], image[None])
    interpreter.invoke()
    return {detail["name"]: interpreter.get_tensor(detail["index"])[0] for detail in interpreter.get_output_details()}


def detector_input(rgb: np.ndarray) -> np.ndarray:
    """The detector's input: RGB in [-1, 1]."""
    return (rgb.astype(np.float32) / 127.5 - 1.0).astype(np.float32)


def landmark_input(rgb: np.ndarray) -> np.ndarray:
    """The landmark model's input: RGB in [0, 1]."""
    return (rgb.astype(np.float32) / 255.0).astype(np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--wheel", type=Path, help=f"use this copy of {WHEEL_FILE} instead of downloading it")
    parser.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as temporary:
        wheel = args.wheel or fetch_wheel(Path(temporary))
        if sha256(wheel.read_bytes()) != WHEEL_SHA256:
            sys.exit(f"error: {wheel} is not the pinned {WHEEL_FILE}")
        with zipfile.ZipFile(wheel) as archive:
            detector, landmarks = (archive.read(MODELS[name]) for name in ("pose_detection.onnx", "pose_landmark_full.onnx"))
    images = inputs()
    names = list(images)
    stored: dict[str, np.ndarray] = {"names": np.array(names)}
    stored["detector_input"] = np.stack([images[name][0] for name in names])
    stored["landmark_input"] = np.stack([images[name][1] for name in names])
    detections = [run(detector, detector_input(image)) for image in stored["detector_input"]]
    marks = [run(landmarks, landmark_input(image)) for image in stored["landmark_input"]]
    stored["detector_boxes"] = np.stack([d["Identity"] for d in detections])
    stored["detector_scores"] = np.stack([d["Identity_1"] for d in detections])
    stored["landmarks"] = np.stack([m["Identity"] for m in marks])
    stored["presence"] = np.stack([m["Identity_1"] for m in marks])
    stored["segmentation"] = np.stack([m["Identity_2"][::MAP_STRIDE_PX, ::MAP_STRIDE_PX] for m in marks])
    stored["heatmaps"] = np.stack([m["Identity_3"][::MAP_STRIDE_PX, ::MAP_STRIDE_PX] for m in marks])
    stored["world_landmarks"] = np.stack([m["Identity_4"] for m in marks])
    stored["map_stride_px"] = np.array(MAP_STRIDE_PX)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(args.out, **stored)
    print(f"wrote {args.out} ({args.out.stat().st_size} bytes): {', '.join(names)}")
    for name, scores in zip(names, stored["detector_scores"], strict=True):
        print(f"  {name}: best anchor {int(scores.argmax())}, score logit {float(scores.max()):.2f}")


if __name__ == "__main__":
    main()
