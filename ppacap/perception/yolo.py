"""The ``onnx`` detection backend: a user-supplied YOLO-pose model (Ultralytics v8 / 11 export).

The standard export takes one RGB image (1, 3, H, W) in [0, 1], letterboxed (scaled to fit,
padded with gray 114 around the centre), and returns (1, 56, N): per anchor the box centre,
width and height in input pixels, the person score, then 17 keypoints as (x, y, confidence).
Decoding keeps anchors above the score threshold, suppresses overlapping boxes (NMS) and maps
boxes and keypoints back to the original image, with onnxruntime; nothing is downloaded.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ppacap.errors import PpacapError
from ppacap.messages.ppacap import BoundingBox, Keypoint2D

CHANNELS = 56
"""4 box values + 1 score + 17 x (x, y, confidence)."""
PAD_VALUE = 114


@dataclass(frozen=True)
class Candidate:
    """One decoded person: box and keypoints in original image pixels."""

    box: BoundingBox
    score: float
    keypoints: list[Keypoint2D]


def letterbox(rgb: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, float, tuple[float, float]]:
    """The model input (1, 3, h, w) float32 for an RGB image, the scale and the (x, y) padding."""
    import cv2

    height, width = size
    scale = min(width / rgb.shape[1], height / rgb.shape[0])
    resized = cv2.resize(rgb, (round(rgb.shape[1] * scale), round(rgb.shape[0] * scale)), interpolation=cv2.INTER_LINEAR)
    pad_x, pad_y = (width - resized.shape[1]) / 2, (height - resized.shape[0]) / 2
    canvas = np.full((height, width, 3), PAD_VALUE, dtype=np.uint8)
    top, left = round(pad_y - 0.1), round(pad_x - 0.1)
    canvas[top : top + resized.shape[0], left : left + resized.shape[1]] = resized
    return (canvas.astype(np.float32) / 255.0).transpose(2, 0, 1)[None], scale, (float(left), float(top))


def decode(
    output: np.ndarray,
    *,
    scale: float,
    padding: tuple[float, float],
    score_threshold: float,
    iou_threshold: float,
    keypoint_threshold: float,
) -> list[Candidate]:
    """Candidates (best first) from a raw (1, 56, N) or (1, N, 56) YOLO-pose output."""
    import cv2

    rows = _rows(output)
    rows = rows[rows[:, 4] >= score_threshold]
    if len(rows) == 0:
        return []
    cx, cy, w, h = rows[:, 0], rows[:, 1], rows[:, 2], rows[:, 3]
    boxes = np.stack([cx - w / 2, cy - h / 2, w, h], axis=1)
    kept = cv2.dnn.NMSBoxes(boxes.tolist(), rows[:, 4].tolist(), score_threshold, iou_threshold)
    keep = np.asarray(kept, dtype=int).reshape(-1)
    keep = keep[np.argsort(-rows[keep, 4], kind="stable")]
    pad_x, pad_y = padding
    out = []
    for i in keep:
        x0, y0, bw, bh = boxes[i]
        box = BoundingBox(
            x_min_px=float((x0 - pad_x) / scale), y_min_px=float((y0 - pad_y) / scale),
            x_max_px=float((x0 + bw - pad_x) / scale), y_max_px=float((y0 + bh - pad_y) / scale),
        )  # fmt: skip
        points = rows[i, 5:].reshape(17, 3)
        keypoints = [
            Keypoint2D(
                x_px=float((x - pad_x) / scale),
                y_px=float((y - pad_y) / scale),
                score=float(np.clip(c, 0.0, 1.0)),
                visible=bool(c >= keypoint_threshold),
            )
            for x, y, c in points
        ]
        out.append(Candidate(box, float(rows[i, 4]), keypoints))
    return out


def _rows(output: np.ndarray) -> np.ndarray:
    output = np.asarray(output)
    if output.ndim == 3 and output.shape[0] == 1:
        if output.shape[1] == CHANNELS:
            return output[0].T.astype(np.float64)
        if output.shape[2] == CHANNELS:
            return output[0].astype(np.float64)
    raise PpacapError(f"model output {list(output.shape)} is not a YOLO-pose layout (1, {CHANNELS}, N) or (1, N, {CHANNELS})")


def iou(a: BoundingBox, b: BoundingBox) -> float:
    """Intersection over union of two boxes."""
    w = max(0.0, min(a.x_max_px, b.x_max_px) - max(a.x_min_px, b.x_min_px))
    h = max(0.0, min(a.y_max_px, b.y_max_px) - max(a.y_min_px, b.y_min_px))
    inter = w * h
    union = (a.x_max_px - a.x_min_px) * (a.y_max_px - a.y_min_px) + (b.x_max_px - b.x_min_px) * (b.y_max_px - b.y_min_px) - inter
    return inter / union if union > 0 else 0.0


def choose(candidates: list[Candidate], previous: BoundingBox | None, *, min_iou: float = 0.3) -> Candidate | None:
    """The actor: the candidate overlapping the previous frame's actor most (identity), else the best."""
    if not candidates:
        return None
    if previous is not None:
        overlaps = [iou(c.box, previous) for c in candidates]
        best = int(np.argmax(overlaps))
        if overlaps[best] >= min_iou:
            return candidates[best]
    return candidates[0]


class YoloPose:
    """An onnxruntime session for a YOLO-pose model file, checked when it is opened."""

    def __init__(self, path: str | os.PathLike[str]) -> None:
        import onnxruntime

        path = Path(path)
        if not path.is_file():
            raise PpacapError(f"{path}: no such model file")
        try:
            self.session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 (onnxruntime raises its own error types for unreadable models)
            raise PpacapError(f"{path}: not a loadable ONNX model ({str(exc).splitlines()[0]})") from None
        inputs, outputs = self.session.get_inputs(), self.session.get_outputs()
        shape = inputs[0].shape if len(inputs) == 1 else None
        if shape is None or len(shape) != 4 or shape[1] not in (3, "3"):
            raise PpacapError(f"{path}: expected one image input (1, 3, H, W), got {[i.shape for i in inputs]}")
        self.input_name = inputs[0].name
        height, width = (int(s) if isinstance(s, int) else 640 for s in shape[2:])
        self.size = (height, width)
        out_shape = outputs[0].shape
        if len(out_shape) != 3 or CHANNELS not in (out_shape[1], out_shape[2]):
            raise PpacapError(f"{path}: output {out_shape} is not a YOLO-pose layout (1, {CHANNELS}, N)")

    def candidates(self, rgb: np.ndarray, *, score_threshold: float, iou_threshold: float, keypoint_threshold: float) -> list[Candidate]:
        tensor, scale, padding = letterbox(rgb, self.size)
        output = self.session.run(None, {self.input_name: tensor})[0]
        return decode(
            output, scale=scale, padding=padding,
            score_threshold=score_threshold, iou_threshold=iou_threshold, keypoint_threshold=keypoint_threshold,
        )  # fmt: skip
