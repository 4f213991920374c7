"""The onnx detection backend, on tiny YOLO-pose-layout models that the tests export themselves."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ppacap.errors import PpacapError
from ppacap.messages.ppacap import BoundingBox
from ppacap.perception.yolo import YoloPose, choose, decode, letterbox

# The tests export with torch's TorchScript exporter (no onnxscript needed); it warns that it is legacy.
pytestmark = [
    pytest.mark.filterwarnings("ignore:You are using the legacy TorchScript-based ONNX export"),
    pytest.mark.filterwarnings("ignore:The feature will be removed"),
]

ANCHORS = 84


def _anchor(cx, cy, w, h, score, keypoints):
    column = np.zeros(56, dtype=np.float32)
    column[:5] = [cx, cy, w, h, score]
    column[5:] = np.asarray(keypoints, dtype=np.float32).ravel()
    return column


def _people() -> np.ndarray:
    """Model-input-space output (1, 56, 84) for a 128x96 image letterboxed into 64x64 (scale 0.5, 8 px bars)."""
    out = np.zeros((1, 56, ANCHORS), dtype=np.float32)
    actor = [[25.0, 23.0 + 1.5 * i, 0.9 if i < 15 else 0.2] for i in range(17)]  # image (50, 30 + 3 i)
    out[0, :, 3] = _anchor(25.0, 33.0, 10.0, 30.0, 0.9, actor)  # image box (40, 20)-(60, 80)
    out[0, :, 4] = _anchor(25.5, 33.0, 10.0, 30.0, 0.8, actor)  # a duplicate: NMS drops it
    other = [[55.0, 20.0, 0.9]] * 17
    out[0, :, 40] = _anchor(55.0, 28.0, 10.0, 30.0, 0.95, other)  # image box (100, 10)-(120, 70)
    return out


def _export(path, output: np.ndarray, size=(64, 64)) -> None:
    class Fixed(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.register_buffer("out", torch.from_numpy(output))

        def forward(self, images):
            return self.out + 0.0 * images.mean()

    torch.onnx.export(Fixed(), torch.zeros(1, 3, *size), str(path), dynamo=False, input_names=["images"], output_names=["output0"])


def test_letterbox_scales_and_pads_around_the_centre():
    image = np.full((96, 128, 3), 200, dtype=np.uint8)
    tensor, scale, (pad_x, pad_y) = letterbox(image, (64, 64))
    assert tensor.shape == (1, 3, 64, 64) and scale == 0.5 and (pad_x, pad_y) == (0.0, 8.0)
    assert np.allclose(tensor[0, :, 0, :], 114 / 255) and np.allclose(tensor[0, :, 32, :], 200 / 255)


def test_decode_suppresses_duplicates_and_maps_back_to_the_image():
    candidates = decode(_people(), scale=0.5, padding=(0.0, 8.0), score_threshold=0.25, iou_threshold=0.45, keypoint_threshold=0.5)
    assert len(candidates) == 2
    other, actor = candidates  # best score first
    assert other.score == pytest.approx(0.95)
    b = actor.box
    assert (b.x_min_px, b.y_min_px, b.x_max_px, b.y_max_px) == pytest.approx((40.0, 20.0, 60.0, 80.0))
    assert [k.visible for k in actor.keypoints] == [True] * 15 + [False] * 2
    assert actor.keypoints[4].x_px == pytest.approx(50.0) and actor.keypoints[4].y_px == pytest.approx(42.0)
    assert choose(candidates, None) is other
    assert choose(candidates, BoundingBox(x_min_px=42, y_min_px=22, x_max_px=61, y_max_px=79)) is actor, "identity kept"
    transposed = decode(
        _people().transpose(0, 2, 1), scale=0.5, padding=(0.0, 8.0), score_threshold=0.25, iou_threshold=0.45, keypoint_threshold=0.5
    )
    assert [c.box for c in transposed] == [c.box for c in candidates]


def test_an_exported_model_detects_through_onnxruntime(tmp_path):
    _export(tmp_path / "pose.onnx", _people())
    model = YoloPose(tmp_path / "pose.onnx")
    assert model.size == (64, 64)
    found = model.candidates(np.zeros((96, 128, 3), np.uint8), score_threshold=0.25, iou_threshold=0.45, keypoint_threshold=0.5)
    assert [round(c.box.x_min_px, 3) for c in found] == [100.0, 40.0]


def test_bad_model_files_are_clear_errors(tmp_path):
    not_onnx = tmp_path / "model.onnx"
    not_onnx.write_bytes(b"definitely not a protobuf")
    with pytest.raises(PpacapError, match="not a loadable ONNX model"):
        YoloPose(not_onnx)
    _export(tmp_path / "wrong.onnx", np.zeros((1, 10, ANCHORS), dtype=np.float32))
    with pytest.raises(PpacapError, match="not a YOLO-pose layout"):
        YoloPose(tmp_path / "wrong.onnx")
    with pytest.raises(PpacapError, match="no such model file"):
        YoloPose(tmp_path / "missing.onnx")


def test_detect_command_with_the_onnx_backend(tmp_path):
    from test_cli import assert_clean_error, invoke, ppacap

    from conftest import EXAMPLE
    from ppacap import topics
    from ppacap.artifacts.container import ArtifactReader

    _export(tmp_path / "pose.onnx", _people())
    out = tmp_path / "det.mcap"
    result = invoke(
        "detect",
        str(EXAMPLE),
        "-o",
        str(out),
        "--backend",
        "onnx",
        "--model",
        str(tmp_path / "pose.onnx"),
        "--cache-dir",
        str(tmp_path / "c"),
    )
    assert result.exit_code == 0, result.output
    detections = [m.decode() for m in ArtifactReader(out).messages([topics.DETECTION])]
    colors = sum(1 for _ in ArtifactReader(EXAMPLE).messages([topics.COLOR]))
    assert len(detections) == colors and all(d.backend == "onnx" for d in detections)
    garbage = tmp_path / "garbage.onnx"
    garbage.write_bytes(b"nope")
    assert_clean_error(
        ppacap(
            "detect",
            str(EXAMPLE),
            "-o",
            str(tmp_path / "x.mcap"),
            "--backend",
            "onnx",
            "--model",
            str(garbage),
            "--cache-dir",
            str(tmp_path / "c"),
        ),
        "not a loadable ONNX model",
    )


def test_one_corrupt_image_is_skipped_with_a_warning(tmp_path):
    from conftest import EXAMPLE
    from ppacap import topics
    from ppacap.artifacts.container import ArtifactReader, RecordingWriter
    from ppacap.pipeline.cache import CacheStore
    from ppacap.pipeline.runner import run_stage
    from ppacap.stages.perception import DETECT, DetectBackend, DetectParams

    source = tmp_path / "one-bad-frame.mcap"
    with RecordingWriter(source) as writer:
        for index, raw in enumerate(ArtifactReader(EXAMPLE).messages([topics.COLOR, topics.CALIBRATION])):
            data = (
                b'{"timestamp":{"sec":0,"nsec":0},"frame_id":"camera","data":"AAAA","format":"jpeg"}'
                if raw.topic == topics.COLOR and index == 6
                else raw.data
            )
            writer.write_raw(raw.topic, schema_name=raw.schema_name, schema_data=raw.schema_data, data=data, log_time_ns=raw.log_time_ns)
    _export(tmp_path / "pose.onnx", _people())
    params = DetectParams(backend=DetectBackend.ONNX, model=tmp_path / "pose.onnx")
    outcome = run_stage(DETECT, params, [source], tmp_path / "det.mcap", cache=CacheStore(tmp_path / "c"))
    colors = sum(1 for _ in ArtifactReader(source).messages([topics.COLOR]))
    assert sum(1 for _ in ArtifactReader(tmp_path / "det.mcap").messages([topics.DETECTION])) == colors - 1
    assert len(outcome.warnings) == 1 and "skipped" in outcome.warnings[0]
