"""The ``pose`` detection backend: MediaPipe's BlazePose (full) on onnxruntime, shipped with ppacap.

Two models, converted from the mediapipe 0.10.21 wheel (ppacap/data/blazepose): a detector that
finds a person's face box and four alignment points in a 224 x 224 letterboxed image, and a
landmark model that reads a 256 x 256 crop (a rotated square, the ROI) and returns 33 landmarks
(+ 2 auxiliary ones that give the next frame's ROI), a presence score, a segmentation mask and
heatmaps. The pre- and post-processing transcribe MediaPipe's pose graphs at v0.10.21
(pose_detection_cpu, pose_landmark_cpu, pose_landmark_by_roi_cpu, pose_detection_to_roi,
pose_landmarks_to_roi, tensors_to_pose_landmarks_and_segmentation) and the calculators they use,
on numpy and OpenCV; MediaPipe's landmark smoothing filter is left out (it would add lag the
tracker already handles).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from enum import Enum
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ppacap.errors import PpacapError
from ppacap.messages.ppacap import BoundingBox, Keypoint2D
from ppacap.perception.detect import box_from_mask
from ppacap.perception.yolo import iou

DETECTOR_SIZE = 224
"""The detector's square input, pixels."""
LANDMARK_SIZE = 256
"""The landmark model's square input, pixels."""
HEATMAP_SIZE = 64
NUM_ANCHORS = 2254
NUM_LANDMARKS = 33
"""BlazePose's landmarks; the model returns 39 (33, 2 auxiliary for the ROI, 4 unused)."""
RAW_LANDMARKS = 39
COCO_FROM_BLAZEPOSE = (0, 2, 5, 7, 8, 11, 12, 13, 14, 15, 16, 23, 24, 25, 26, 27, 28)
"""BlazePose's index of each COCO-17 keypoint (nose, eyes, ears, shoulders, elbows, wrists, hips, knees, ankles)."""

ANCHOR_STRIDES = (8, 16, 32, 32, 32)
"""SsdAnchorsCalculator's strides for pose_detection (its scales, 0.1484375-0.75, do not matter: the
anchors have a fixed size)."""
ROI_SCALE = 1.25
"""RectTransformationCalculator's scale of the ROI around the alignment points (square_long)."""
HEATMAP_KERNEL = 7
HEATMAP_MIN_CONFIDENCE = 0.5
SUPPRESSION_IOU = 0.3
SCORE_CLIP = 100.0
PRIOR_SCALE = 1.3
"""The ROI around a caller's body-sized box: this many times its longer side, about the 1.35 body
heights of a detection's ROI. Measured at 5 and 8 m on 24 renders each: 1.2-1.35 give median
keypoint errors of 1.2-2.1 px, 1.5 gives 1.8-2.6 px and more left/right swaps, 1.7 gives 2.3-3.8 px."""
SMALL_BOX_PX = 160.0
"""A prior box shorter than this gets the detector on an upscaled crop around it, not the full frame."""
CROP_SCALE = 2.0
"""The detector's crop around a small prior box: this many times its longer side."""
MIN_CROP_PX = 96.0
TILE_FRACTION = 0.6
"""Tiles for a small actor without a prior: squares of this fraction of the image's shorter side
(6 at 640 x 480, overlapping by a third: the actor at 8 m, about 90 px tall, lies whole in one)."""
PIXEL_CENTRE = 0.5
"""ppacap's pixel centres are at integer + 0.5 (docs/conventions.md), OpenCV's and so MediaPipe's at
integers: the pipeline runs in MediaPipe's coordinates (its outputs match MediaPipe's to 0.1-0.3 px
on renders) and shifts only what comes in (a prior box) and goes out (landmarks)."""
MIN_MASK_PIXELS = 64
"""A segmentation mask with fewer pixels (in the 256 x 256 crop) is not used for the box."""


class PosePath(str, Enum):
    """How a frame's person was found (cheapest first)."""

    TRACKING = "tracking"
    """The landmark model on the ROI from the previous frame's landmarks (MediaPipe's tracking)."""
    PRIOR = "prior"
    """The landmark model on a crop around the box the caller predicted (e.g. the Kalman track)."""
    DETECTOR = "detector"
    """The full-frame detector, then the landmark model on its ROI."""
    DETECTOR_CROP = "detector-crop"
    """The detector on an upscaled crop around the prior, or on tiles: a small, distant actor."""


class BoxSource(str, Enum):
    """Where a result's box comes from."""

    MASK = "mask"
    """The segmentation mask (tight around the body; IoU about 0.99 with the true box on renders)."""
    LANDMARKS = "landmarks"
    """The landmarks' extent (the mask was too small to use): misses hair, hands' and feet's ends."""


@dataclass(frozen=True)
class PoseResult:
    """One person found in an image.

    ``keypoints`` are COCO-17 from BlazePose's 33, scored with the landmark's visibility; ``visible``
    means "inside the image with visibility >= the threshold". BlazePose's visibility does not
    mean unoccluded: joints hidden behind the body read about 1.0, and the face reads visible
    from behind.
    """

    box: BoundingBox
    box_source: BoxSource
    score: float
    """The landmark model's presence score."""
    keypoints: list[Keypoint2D]
    landmarks_px: np.ndarray
    """(33, 3): x and y in image pixels (ppacap's, centres at integer + 0.5), visibility."""
    path: PosePath


@dataclass(frozen=True)
class Roi:
    """A rotated square, the crop a model reads: MediaPipe's NormalizedRect in pixels, in OpenCV's
    pixel coordinates as MediaPipe uses them (the full image's centre at (W/2, H/2))."""

    centre_x_px: float
    centre_y_px: float
    side_px: float
    rotation_rad: float = 0.0

    def image_from_tensor(self, size: int) -> np.ndarray:
        """The 2 x 3 affine taking tensor pixels (0..size) to image pixels: the ROI's corners to the tensor's."""
        c, s = math.cos(self.rotation_rad), math.sin(self.rotation_rad)
        k = self.side_px / size
        linear = np.array([[c * k, -s * k], [s * k, c * k]])
        offset = np.array([self.centre_x_px, self.centre_y_px]) - linear @ np.array([size / 2, size / 2])
        return np.hstack([linear, offset[:, None]])


def ssd_anchors() -> np.ndarray:
    """The detector's 2254 anchor centres (x, y), normalized: SsdAnchorsCalculator with pose_detection's
    options (fixed anchor size, so the widths and heights are all 1 and not returned).

    Layers sharing a stride are merged: per grid cell, each merged layer contributes its aspect
    ratio 1.0 anchor and its interpolated-scale anchor, so 2 per cell at strides 8 and 16 and 6 at 32.
    """
    centres = []
    layer = 0
    while layer < len(ANCHOR_STRIDES):
        last = layer
        per_cell = 0
        while last < len(ANCHOR_STRIDES) and ANCHOR_STRIDES[last] == ANCHOR_STRIDES[layer]:
            per_cell += 2  # aspect ratio 1.0 + interpolated scale aspect ratio 1.0
            last += 1
        cells = math.ceil(DETECTOR_SIZE / ANCHOR_STRIDES[layer])
        y, x = np.mgrid[0:cells, 0:cells]
        grid = np.stack([(x.ravel() + 0.5) / cells, (y.ravel() + 0.5) / cells], axis=1)
        centres.append(np.repeat(grid, per_cell, axis=0))
        layer = last
    return np.concatenate(centres).astype(np.float32)


@dataclass(frozen=True)
class PoseDetection:
    """One detector output after suppression, in image pixels (MediaPipe's coordinates, ``Roi``): the face box, its score and the 4
    alignment points (hips' centre, a point on the circle around the body, shoulders' centre, a
    point on the circle around the upper body)."""

    box_px: np.ndarray
    """(4,): x_min, y_min, x_max, y_max."""
    keypoints_px: np.ndarray
    """(4, 2)."""
    score: float


def decode_detections(raw_boxes: np.ndarray, raw_scores: np.ndarray, anchors: np.ndarray, *, min_score: float) -> list[PoseDetection]:
    """TensorsToDetectionsCalculator (XYWH boxes, 4 keypoints, scale 224, sigmoid scores clipped at 100)
    then weighted NonMaxSuppression (IoU 0.3), in normalized tensor coordinates; best first."""
    scores = _sigmoid(np.clip(raw_scores.reshape(-1).astype(np.float64), -SCORE_CLIP, SCORE_CLIP))
    keep = np.flatnonzero(scores >= min_score)
    if len(keep) == 0:
        return []
    raw = raw_boxes.reshape(-1, 12)[keep].astype(np.float64)
    centre = raw[:, 0:2] / DETECTOR_SIZE + anchors[keep]
    size = raw[:, 2:4] / DETECTOR_SIZE
    boxes = np.hstack([centre - size / 2, centre + size / 2])
    keypoints = raw[:, 4:12].reshape(-1, 4, 2) / DETECTOR_SIZE + anchors[keep][:, None, :]
    return weighted_suppression(boxes, keypoints, scores[keep], threshold=SUPPRESSION_IOU)


def weighted_suppression(boxes: np.ndarray, keypoints: np.ndarray, scores: np.ndarray, *, threshold: float) -> list[PoseDetection]:
    """MediaPipe's WEIGHTED non-max suppression: the best remaining detection, with its box and
    keypoints replaced by the score-weighted mean of all it overlaps by more than ``threshold``
    (itself included); repeated on the rest. Best first."""
    order = np.argsort(-scores, kind="stable")
    out = []
    while len(order):
        ious = _ious(boxes[order[0]], boxes[order])
        group, order = order[ious > threshold], order[ious <= threshold]
        if len(group) == 0:  # a degenerate box overlaps nothing, not even itself
            group, order = order[:1], order[1:]
        w = scores[group][:, None]
        out.append(
            PoseDetection(
                box_px=(boxes[group] * w).sum(axis=0) / w.sum(),
                keypoints_px=(keypoints[group] * w[:, :, None]).sum(axis=0) / w.sum(),
                score=float(scores[group[0]]),
            )
        )
    return out


def _ious(box: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    w = np.clip(np.minimum(box[2], boxes[:, 2]) - np.maximum(box[0], boxes[:, 0]), 0.0, None)
    h = np.clip(np.minimum(box[3], boxes[:, 3]) - np.maximum(box[1], boxes[:, 1]), 0.0, None)
    inter = w * h
    union = (box[2] - box[0]) * (box[3] - box[1]) + (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1]) - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1.0), 0.0)


def roi_from_alignment(centre_px: np.ndarray, scale_px: np.ndarray) -> Roi:
    """AlignmentPointsRectsCalculator (rotation from the centre to the scale point, target 90 degrees)
    then RectTransformationCalculator (x 1.25, square long): the landmark model's crop."""
    dx, dy = float(scale_px[0] - centre_px[0]), float(scale_px[1] - centre_px[1])
    side = 2.0 * math.hypot(dx, dy) * ROI_SCALE
    rotation = math.remainder(math.pi / 2 - math.atan2(-dy, dx), 2 * math.pi)
    return Roi(float(centre_px[0]), float(centre_px[1]), side, rotation)


def roi_from_box(box: BoundingBox, *, scale: float) -> Roi:
    """An upright square crop around a box (ppacap's pixel coordinates): ``scale`` times its longer side."""
    side = scale * max(box.x_max_px - box.x_min_px, box.y_max_px - box.y_min_px)
    return Roi((box.x_min_px + box.x_max_px) / 2 - PIXEL_CENTRE, (box.y_min_px + box.y_max_px) / 2 - PIXEL_CENTRE, side)


def refine_from_heatmap(landmarks: np.ndarray, heatmap: np.ndarray) -> np.ndarray:
    """RefineLandmarksFromHeatmapCalculator (kernel 7, min confidence 0.5): each landmark (normalized x, y)
    moved to the sigmoid-weighted mean cell of the heatmap around it where the heatmap is confident."""
    out = landmarks.copy()
    rows, cols, _ = heatmap.shape
    offset = (HEATMAP_KERNEL - 1) // 2
    for i, (x, y) in enumerate(landmarks[:, :2]):
        col, row = int(x * cols), int(y * rows)  # truncation toward zero, as the C++ int conversion
        if not (0 <= col < cols and 0 <= row < rows):
            continue
        r0, r1 = max(0, row - offset), min(rows, row + offset + 1)
        c0, c1 = max(0, col - offset), min(cols, col + offset + 1)
        confidence = _sigmoid(heatmap[r0:r1, c0:c1, i].astype(np.float64))
        total = confidence.sum()
        if confidence.max() >= HEATMAP_MIN_CONFIDENCE and total > 0:
            grid_r, grid_c = np.mgrid[r0:r1, c0:c1]
            out[i, 0] = (grid_c * confidence).sum() / cols / total
            out[i, 1] = (grid_r * confidence).sum() / rows / total
    return out


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-np.clip(x, -80.0, 80.0)))  # clipped: exp overflows beyond about 700


def shipped_model_paths() -> tuple[Path, Path]:
    """The detector and landmark models shipped in the package."""
    folder = resources.files("ppacap") / "data" / "blazepose"
    return Path(str(folder / "pose_detection.onnx")), Path(str(folder / "pose_landmark_full.onnx"))


class _Model:
    """An onnxruntime session on one model file, its outputs found by shape; one PpacapError naming the file otherwise."""

    def __init__(self, path: Path, *, input_shape: list[int], output_shapes: dict[str, list[int]], threads: int) -> None:
        import onnxruntime

        if not path.is_file():
            raise PpacapError(f"{path}: no such BlazePose model file")
        options = onnxruntime.SessionOptions()
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
        try:
            self.session = onnxruntime.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 (onnxruntime raises its own error types for unreadable models)
            raise PpacapError(
                f"{path}: not a loadable ONNX model ({str(exc).splitlines()[0] if str(exc) else type(exc).__name__})"
            ) from None
        inputs = self.session.get_inputs()
        if len(inputs) != 1 or list(inputs[0].shape) != input_shape:
            raise PpacapError(f"{path}: not a BlazePose model: expected one input {input_shape}, got {[i.shape for i in inputs]}")
        self.input_name = inputs[0].name
        by_shape = {tuple(o.shape): o.name for o in self.session.get_outputs()}
        missing = [name for name, shape in output_shapes.items() if tuple(shape) not in by_shape]
        if missing:
            got = [o.shape for o in self.session.get_outputs()]
            raise PpacapError(f"{path}: not a BlazePose model: no output shaped {[output_shapes[m] for m in missing]} (got {got})")
        self.names = list(output_shapes)
        self.output_names = [by_shape[tuple(output_shapes[name])] for name in self.names]

    def run(self, tensor: np.ndarray) -> dict[str, np.ndarray]:
        return dict(zip(self.names, self.session.run(self.output_names, {self.input_name: tensor}), strict=True))


class BlazePose:
    """The person detector: tracking from frame to frame, a caller's prior, the detector when both fail."""

    def __init__(
        self,
        *,
        detector_path: str | os.PathLike[str] | None = None,
        landmark_path: str | os.PathLike[str] | None = None,
        threads: int = 2,
        min_detection_score: float = 0.5,
        min_presence: float = 0.5,
        min_visibility: float = 0.5,
    ) -> None:
        shipped_detector, shipped_landmark = shipped_model_paths()
        self.detector = _Model(
            Path(detector_path) if detector_path is not None else shipped_detector,
            input_shape=[1, DETECTOR_SIZE, DETECTOR_SIZE, 3],
            output_shapes={"boxes": [1, NUM_ANCHORS, 12], "scores": [1, NUM_ANCHORS, 1]},
            threads=threads,
        )
        self.landmark = _Model(
            Path(landmark_path) if landmark_path is not None else shipped_landmark,
            input_shape=[1, LANDMARK_SIZE, LANDMARK_SIZE, 3],
            output_shapes={
                "landmarks": [1, RAW_LANDMARKS * 5],
                "presence": [1, 1],
                "segmentation": [1, LANDMARK_SIZE, LANDMARK_SIZE, 1],
                "heatmap": [1, HEATMAP_SIZE, HEATMAP_SIZE, RAW_LANDMARKS],
            },
            threads=threads,
        )
        self.min_detection_score = min_detection_score
        self.min_presence = min_presence
        self.min_visibility = min_visibility
        self.anchors = ssd_anchors()
        self._roi: Roi | None = None

    def reset(self) -> None:
        """Forget the tracking state: the next call starts from the prior or the detector."""
        self._roi = None

    def detect(self, rgb: np.ndarray, *, prior: BoundingBox | None = None) -> PoseResult | None:
        """The person in an H x W x 3 uint8 RGB image, None when there is none (or the image is empty or odd).

        Tries, in order: the ROI tracked from the previous call (dropped if what it finds misses
        ``prior``: the caller's track says who the actor is), a crop around ``prior`` (a box
        predicted for this frame), the full-frame detector (skipped for a small prior), then the
        detector on an upscaled crop around the prior or, without one, on tiles.
        """
        image = _as_rgb(rgb)
        if image is None:
            self._roi = None
            return None
        if prior is not None and not _usable_box(prior):
            prior = None
        attempts: list[tuple[PosePath, Roi]] = []
        if self._roi is not None:
            attempts.append((PosePath.TRACKING, self._roi))
        if prior is not None:
            attempts.append((PosePath.PRIOR, roi_from_box(prior, scale=PRIOR_SCALE)))
        for path, roi in attempts:
            found = self._landmarks(image, roi, path=path)
            if found is not None and (path is not PosePath.TRACKING or prior is None or iou(found.box, prior) > 0.0):
                return found
        self._roi = None
        height, width = image.shape[:2]
        stages: list[tuple[PosePath, list[Roi]]] = []
        if prior is None or prior.y_max_px - prior.y_min_px >= SMALL_BOX_PX:
            stages.append((PosePath.DETECTOR, [Roi(width / 2, height / 2, float(max(width, height)))]))
        if prior is not None:
            crop = roi_from_box(prior, scale=CROP_SCALE)
            stages.append((PosePath.DETECTOR_CROP, [Roi(crop.centre_x_px, crop.centre_y_px, max(crop.side_px, MIN_CROP_PX))]))
        else:
            stages.append((PosePath.DETECTOR_CROP, tiles(width, height)))
        for path, rois in stages:
            detections = [d for roi in rois for d in self._detections(image, roi)]
            for detection in sorted(detections, key=lambda d: -d.score):
                found = self._landmarks(image, roi_from_alignment(detection.keypoints_px[0], detection.keypoints_px[1]), path=path)
                if found is not None:
                    return found
        return None

    def _detections(self, image: np.ndarray, roi: Roi) -> list[PoseDetection]:
        """The detector on one (upright) crop, keep_aspect_ratio letterboxing and a zero border as
        pose_detection_cpu; detections in image pixels."""

        image_from_tensor = roi.image_from_tensor(DETECTOR_SIZE)
        crop = _warp(image, image_from_tensor, (DETECTOR_SIZE, DETECTOR_SIZE), outside=0.0)
        tensor = (crop.astype(np.float32) / 127.5 - 1.0)[None]
        out = self.detector.run(tensor)
        found = decode_detections(out["boxes"][0], out["scores"][0], self.anchors, min_score=self.min_detection_score)
        linear, offset = image_from_tensor[:, :2], image_from_tensor[:, 2]
        return [
            PoseDetection(
                box_px=np.concatenate([d.box_px[:2] * DETECTOR_SIZE @ linear.T + offset, d.box_px[2:] * DETECTOR_SIZE @ linear.T + offset]),
                keypoints_px=(d.keypoints_px * DETECTOR_SIZE) @ linear.T + offset,
                score=d.score,
            )
            for d in found
        ]

    def _landmarks(self, image: np.ndarray, roi: Roi, *, path: PosePath) -> PoseResult | None:
        """The landmark model on one ROI (pose_landmark_by_roi_cpu); on success the next call's ROI
        comes from the auxiliary landmarks (pose_landmarks_to_roi)."""

        if not (roi.side_px > 1.0 and math.isfinite(roi.side_px)):
            return None
        image_from_tensor = roi.image_from_tensor(LANDMARK_SIZE)
        crop = _warp(image, image_from_tensor, (LANDMARK_SIZE, LANDMARK_SIZE), outside=None)
        out = self.landmark.run((crop.astype(np.float32) / 255.0)[None])
        presence = float(out["presence"].reshape(-1)[0])
        if not presence >= self.min_presence:
            return None
        raw = out["landmarks"].reshape(RAW_LANDMARKS, 5).astype(np.float64)
        normalized = raw[:, :2] / LANDMARK_SIZE
        normalized = refine_from_heatmap(normalized, out["heatmap"][0])
        linear, offset = image_from_tensor[:, :2], image_from_tensor[:, 2]
        points = (normalized * LANDMARK_SIZE) @ linear.T + offset
        visibility = _sigmoid(raw[:, 3])
        self._roi = roi_from_alignment(points[33], points[34])
        height, width = image.shape[:2]
        landmarks = np.hstack([points[:NUM_LANDMARKS] + PIXEL_CENTRE, visibility[:NUM_LANDMARKS, None]])
        box, source = self._box(out["segmentation"][0, :, :, 0], image_from_tensor, landmarks, (width, height))
        keypoints = []
        for x, y, v in landmarks[list(COCO_FROM_BLAZEPOSE)]:
            inside = 0.0 <= x < width and 0.0 <= y < height
            keypoints.append(Keypoint2D(x_px=float(x), y_px=float(y), score=float(v), visible=bool(inside and v >= self.min_visibility)))
        return PoseResult(box=box, box_source=source, score=min(presence, 1.0), keypoints=keypoints, landmarks_px=landmarks, path=path)

    @staticmethod
    def _box(
        logits: np.ndarray, image_from_tensor: np.ndarray, landmarks: np.ndarray, size: tuple[int, int]
    ) -> tuple[BoundingBox, BoxSource]:
        """The mask's box (the sigmoid mask warped back into the image, > 0.5), or the landmarks' when the mask is too small."""
        import cv2

        width, height = size
        if np.count_nonzero(logits > 0.0) >= MIN_MASK_PIXELS:
            corners = np.array([[0, 0], [LANDMARK_SIZE, 0], [0, LANDMARK_SIZE], [LANDMARK_SIZE, LANDMARK_SIZE]], float)
            spread = corners @ image_from_tensor[:, :2].T + image_from_tensor[:, 2]
            x0, y0 = np.clip(np.floor(spread.min(axis=0)), 0, [width, height]).astype(int)
            x1, y1 = np.clip(np.ceil(spread.max(axis=0)), 0, [width, height]).astype(int)
            if x1 > x0 and y1 > y0:
                window_from_tensor = image_from_tensor.copy()
                window_from_tensor[:, 2] -= [x0, y0]
                warped = _warp(logits.astype(np.float32), cv2.invertAffineTransform(window_from_tensor), (x1 - x0, y1 - y0), outside=-100.0)
                box = box_from_mask(warped > 0.0)
                if box is not None:
                    return (
                        BoundingBox(
                            x_min_px=box.x_min_px + x0, y_min_px=box.y_min_px + y0, x_max_px=box.x_max_px + x0, y_max_px=box.y_max_px + y0
                        ),
                        BoxSource.MASK,
                    )
        xy = np.clip(landmarks[:, :2], 0.0, [width, height])
        (x_min, y_min), (x_max, y_max) = xy.min(axis=0), xy.max(axis=0)
        return BoundingBox(x_min_px=float(x_min), y_min_px=float(y_min), x_max_px=float(x_max), y_max_px=float(y_max)), BoxSource.LANDMARKS


def _warp(source: np.ndarray, source_from_target: np.ndarray, size: tuple[int, int], *, outside: float | None) -> np.ndarray:
    """``source`` resampled (bilinear) onto a ``size`` (width, height) grid through an affine in
    OpenCV's pixel coordinates, as ImageToTensorCalculator does. ``outside``: the value of pixels
    outside the source, None to repeat its edge (BORDER_REPLICATE)."""
    import cv2

    flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
    if outside is None:
        return cv2.warpAffine(source, source_from_target, size, flags=flags, borderMode=cv2.BORDER_REPLICATE)
    return cv2.warpAffine(source, source_from_target, size, flags=flags, borderMode=cv2.BORDER_CONSTANT, borderValue=outside)


def tiles(width: int, height: int) -> list[Roi]:
    """Overlapping upright squares covering the image, for a small actor the full-frame detector misses."""
    side = max(TILE_FRACTION * min(width, height), 1.0)
    step = side * 2 / 3
    xs = _starts(width, side, step)
    ys = _starts(height, side, step)
    return [Roi(x + side / 2, y + side / 2, side) for y in ys for x in xs]


def _starts(length: int, side: float, step: float) -> list[float]:
    if length <= side:
        return [(length - side) / 2]
    count = math.ceil((length - side) / step) + 1
    return [i * (length - side) / (count - 1) for i in range(count)]


def _usable_box(box: BoundingBox) -> bool:
    values = (box.x_min_px, box.y_min_px, box.x_max_px, box.y_max_px)
    return all(math.isfinite(v) for v in values) and box.x_max_px - box.x_min_px > 1.0 and box.y_max_px - box.y_min_px > 1.0


def _as_rgb(rgb: Any) -> np.ndarray | None:
    """The image as a contiguous H x W x 3 uint8 array (grey and RGBA converted), None if it is not an image."""
    image = np.asarray(rgb)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or image.shape[0] < 2 or image.shape[1] < 2:
        return None
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.shape[2] == 4:
        image = image[:, :, :3]
    if image.shape[2] != 3:
        return None
    return np.ascontiguousarray(image)
