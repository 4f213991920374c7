"""The BlazePose models that ship converted to ONNX (ppacap/data/blazepose) against the original TFLite models.

tests/data/blazepose/reference.npz holds three inputs (Grace Hopper's photo from matplotlib, a
seeded random image, a render of the simulated actor) and what MediaPipe's TFLite models gave on
them (scripts/blazepose_reference.py, run once with a TFLite interpreter). onnxruntime must give
the same within tolerances that hold on any CPU: the converted networks are the original ones
(same fp16 weights, float32 arithmetic), so only the summation order differs. The TFLite
interpreter's own kernels (XNNPACK against its builtin ones) differ by as much on these inputs.
"""

from __future__ import annotations

import fnmatch
import hashlib
import re
import tomllib
from importlib import resources

import numpy as np
import onnxruntime
import pytest

from conftest import REPO

REFERENCE = REPO / "tests" / "data" / "blazepose" / "reference.npz"
INPUTS = ("grace_hopper", "random", "render")
SHIPPED = ("pose_detection.onnx", "pose_landmark_full.onnx", "LICENSE", "NOTICE.md")
# Tolerances (absolute): detector box regressors in input pixels (224 px side) and score logits;
# landmark x, y in input pixels (256 px side), z in the same scale, visibility and presence logits;
# world landmarks in metres; heatmaps as the model gives them; segmentation as probabilities
# (its logits reach +-1,700, where fp32 summation order moves them by a few units).
BOX_PX = 1e-2
SCORE_LOGIT = 1e-2
LANDMARK_XY_PX = 2e-2
LANDMARK_Z = 5e-2
LANDMARK_LOGIT = 1e-2
PRESENCE = 1e-3
WORLD_M = 1e-3
HEATMAP = 1e-2
SEGMENTATION_PROBABILITY = 2e-2


def _model_path(name: str):
    return resources.files("ppacap") / "data" / "blazepose" / name


def _session(name: str) -> onnxruntime.InferenceSession:
    options = onnxruntime.SessionOptions()
    options.intra_op_num_threads = 1
    return onnxruntime.InferenceSession(str(_model_path(name)), options, providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def reference() -> dict[str, np.ndarray]:
    with np.load(REFERENCE) as stored:
        values = dict(stored)
    assert tuple(values["names"]) == INPUTS
    return values


@pytest.fixture(scope="module")
def detector() -> onnxruntime.InferenceSession:
    return _session("pose_detection.onnx")


@pytest.fixture(scope="module")
def landmark_model() -> onnxruntime.InferenceSession:
    return _session("pose_landmark_full.onnx")


def _io(session: onnxruntime.InferenceSession) -> tuple[list[tuple[str, list]], list[tuple[str, list]]]:
    return [(i.name, i.shape) for i in session.get_inputs()], [(o.name, o.shape) for o in session.get_outputs()]


def test_the_models_have_blazepose_tensors(detector, landmark_model):
    assert _io(detector) == ([("input_1", [1, 224, 224, 3])], [("Identity", [1, 2254, 12]), ("Identity_1", [1, 2254, 1])])
    assert _io(landmark_model) == (
        [("input_1", [1, 256, 256, 3])],
        [
            ("Identity", [1, 195]),
            ("Identity_1", [1, 1]),
            ("Identity_2", [1, 256, 256, 1]),
            ("Identity_3", [1, 64, 64, 39]),
            ("Identity_4", [1, 117]),
        ],
    )


@pytest.mark.parametrize("index", range(len(INPUTS)), ids=INPUTS)
def test_the_detector_matches_tflite(reference, detector, index):
    rgb = reference["detector_input"][index]
    boxes, scores = detector.run(None, {"input_1": (rgb[None].astype(np.float32) / 127.5 - 1.0).astype(np.float32)})
    expected_boxes, expected_scores = reference["detector_boxes"][index], reference["detector_scores"][index]
    assert np.abs(boxes[0] - expected_boxes).max() <= BOX_PX
    assert np.abs(scores[0] - expected_scores).max() <= SCORE_LOGIT
    assert scores[0].argmax() == expected_scores.argmax()


@pytest.mark.parametrize("index", range(len(INPUTS)), ids=INPUTS)
def test_the_landmark_model_matches_tflite(reference, landmark_model, index):
    rgb = reference["landmark_input"][index]
    landmarks, presence, segmentation, heatmaps, world = landmark_model.run(None, {"input_1": (rgb[None].astype(np.float32) / 255.0)})
    got, expected = landmarks[0].reshape(39, 5), reference["landmarks"][index].reshape(39, 5)
    assert np.abs(got[:, :2] - expected[:, :2]).max() <= LANDMARK_XY_PX
    assert np.abs(got[:, 2] - expected[:, 2]).max() <= LANDMARK_Z
    assert np.abs(got[:, 3:] - expected[:, 3:]).max() <= LANDMARK_LOGIT
    assert np.abs(presence[0] - reference["presence"][index]).max() <= PRESENCE
    assert np.abs(world[0] - reference["world_landmarks"][index]).max() <= WORLD_M
    stride = int(reference["map_stride_px"])
    assert np.abs(heatmaps[0, ::stride, ::stride] - reference["heatmaps"][index]).max() <= HEATMAP

    def probability(logits: np.ndarray) -> np.ndarray:
        return 1.0 / (1.0 + np.exp(-np.clip(logits.astype(np.float64), -50.0, 50.0)))

    expected_probability = probability(reference["segmentation"][index])
    assert np.abs(probability(segmentation[0, ::stride, ::stride]) - expected_probability).max() <= SEGMENTATION_PROBABILITY


def test_the_detector_finds_the_people_and_nothing_in_noise(reference, detector, landmark_model):
    # MediaPipe's threshold: sigmoid(score logit) >= 0.5 at the best anchor, pose presence >= 0.5 on a crop.
    for index, name in enumerate(INPUTS):
        rgb = reference["detector_input"][index]
        _, scores = detector.run(None, {"input_1": (rgb[None].astype(np.float32) / 127.5 - 1.0).astype(np.float32)})
        assert (scores.max() > 0) == (name != "random"), name
    for name in ("render", "random"):
        rgb = reference["landmark_input"][INPUTS.index(name)]
        presence = landmark_model.run(["Identity_1"], {"input_1": (rgb[None].astype(np.float32) / 255.0)})[0]
        assert (presence.item() >= 0.5) == (name == "render"), name


def test_the_licence_and_notice_ship_with_the_models():
    for name in SHIPPED:
        assert _model_path(name).is_file(), name
    licence = _model_path("LICENSE").read_text()
    assert "Apache License" in licence and "Version 2.0, January 2004" in licence
    notice = _model_path("NOTICE.md").read_text()
    for name in ("pose_detection.onnx", "pose_landmark_full.onnx"):
        digest = hashlib.sha256(_model_path(name).read_bytes()).hexdigest()
        assert re.search(rf"`{re.escape(name)}`: `{digest}`", notice), f"NOTICE.md does not give {name}'s sha256 {digest}"


def test_the_package_data_lists_the_models_licence_and_notice():
    package_data = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]["ppacap"]
    for name in SHIPPED:
        assert any(fnmatch.fnmatch(f"data/blazepose/{name}", pattern) for pattern in package_data), name
