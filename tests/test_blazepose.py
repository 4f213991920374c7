"""The pose backend: BlazePose's pre- and post-processing on a real photo, on the simulator's
renders (near and far), on images without a person, and with broken model files."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from conftest import EXAMPLE, REPO
from ppacap.errors import PpacapError
from ppacap.geometry.camera import CameraPreset
from ppacap.messages.ppacap import BoundingBox
from ppacap.perception import blazepose
from ppacap.perception.blazepose import NUM_ANCHORS, BlazePose, BoxSource, PosePath, ssd_anchors, weighted_suppression
from ppacap.perception.detect import box_from_mask
from ppacap.perception.localize import body_box
from ppacap.perception.yolo import iou
from ppacap.sim.views import ActorView, actor_views

KEYPOINT_ERROR_PX = 4.0
"""Bound on the median distance (px) between BlazePose's COCO keypoints and the simulator's projected
true joints in a view (measured: 1.0-2.3 px at 4-8 m); the two define some joints a little differently."""


@pytest.fixture(scope="module")
def model() -> BlazePose:
    return BlazePose(threads=2)


def sample_image(name: str) -> np.ndarray:
    import matplotlib.cbook

    with Image.open(matplotlib.cbook.get_sample_data(name)) as image:
        return np.asarray(image.convert("RGB"))


def renders(body, distance_m: float, count: int) -> list[ActorView]:
    return actor_views(CameraPreset.D435.spec(), body, distance_m=distance_m, count=count)


def keypoint_error_px(result, view: ActorView) -> float:
    found = np.array([[k.x_px, k.y_px] for k in result.keypoints])
    return float(np.median(np.linalg.norm(found - view.keypoints_px, axis=1)))


def test_anchors_follow_the_ssd_anchor_calculator():
    """2254 anchors: strides 8 and 16 give 2 per cell (aspect 1 and the interpolated scale), the three
    stride-32 layers merge into 6 per cell; centres at (cell + 0.5) / cells, row by row."""
    anchors = ssd_anchors()
    assert anchors.shape == (NUM_ANCHORS, 2) == (28 * 28 * 2 + 14 * 14 * 2 + 7 * 7 * 6, 2)
    expected = {
        0: (0.5 / 28, 0.5 / 28),
        1: (0.5 / 28, 0.5 / 28),
        2: (1.5 / 28, 0.5 / 28),
        56: (0.5 / 28, 1.5 / 28),  # the second row of the 28 x 28 grid
        1567: (27.5 / 28, 27.5 / 28),
        1568: (0.5 / 14, 0.5 / 14),
        1959: (13.5 / 14, 13.5 / 14),
        1960: (0.5 / 7, 0.5 / 7),
        1965: (0.5 / 7, 0.5 / 7),
        1966: (1.5 / 7, 0.5 / 7),
        2253: (6.5 / 7, 6.5 / 7),
    }
    for index, centre in expected.items():
        np.testing.assert_allclose(anchors[index], centre, rtol=1e-6, err_msg=f"anchor {index}")


def test_landmarks_match_mediapipe_itself(model, body):
    """Against mediapipe 0.10.21's own landmarks (scripts/blazepose_mediapipe_landmarks.py, made once
    in a throw-away environment): on the renders within 0.5 px (median; measured 0.06-0.26) and 4 px
    (every landmark: in one render an ankle's heatmap peaks at 0.488 here, under the refinement's 0.5
    gate, and MediaPipe's refines it, 2.6 px away; the knee above it differs by 1.7 px);
    on the photo, whose crop is extrapolated from a body cut at the chest (1750 px for a 600 px
    image, 6.8 px per crop pixel), the face and shoulders within 4 px. MediaPipe's pixels are
    OpenCV's (centres at integers), ppacap's at integer + 0.5."""
    reference = np.load(REPO / "tests" / "data" / "blazepose" / "mediapipe_landmarks.npz")["landmarks"]
    images = [sample_image("grace_hopper.jpg")] + [v.color for v in renders(body, 3.0, 4)]
    assert len(images) == len(reference)
    for index, (rgb, theirs) in enumerate(zip(images, reference, strict=True)):
        model.reset()
        found = model.detect(rgb)
        assert found is not None and found.path is PosePath.DETECTOR
        offset = np.linalg.norm(found.landmarks_px[:, :2] - blazepose.PIXEL_CENTRE - theirs[:, :2], axis=1)
        if index == 0:
            assert offset[:13].max() < 4.0
        else:
            assert np.median(offset) < 0.5 and offset.max() < 4.0, f"render {index}: {offset.round(2)}"
        np.testing.assert_allclose(found.landmarks_px[:, 2], theirs[:, 2], atol=0.1)


def test_weighted_suppression_averages_the_overlapping_detections_by_score():
    boxes = np.array([[0.0, 0.0, 1.0, 1.0], [0.1, 0.0, 1.1, 1.0], [5.0, 5.0, 6.0, 6.0]])
    keypoints = np.array([[[0.0, 0.0]] * 4, [[1.0, 1.0]] * 4, [[5.0, 5.0]] * 4])
    scores = np.array([0.9, 0.6, 0.7])
    first, second = weighted_suppression(boxes, keypoints, scores, threshold=0.3)
    np.testing.assert_allclose(first.box_px, [0.04, 0.0, 1.04, 1.0])
    np.testing.assert_allclose(first.keypoints_px[0], [0.4, 0.4])
    assert first.score == 0.9 and second.score == 0.7
    np.testing.assert_allclose(second.box_px, boxes[2])


def test_a_real_photo_of_a_person(model):
    """Grace Hopper's portrait (600 x 512): the face keypoints on the face, the shoulders below it, left on the image's right."""
    model.reset()
    found = model.detect(sample_image("grace_hopper.jpg"))
    assert found is not None and found.path is PosePath.DETECTOR and found.score > 0.9
    k = found.keypoints
    nose, left_eye, right_eye, left_shoulder, right_shoulder = k[0], k[1], k[2], k[5], k[6]
    assert 230 < nose.x_px < 300 and 190 < nose.y_px < 250
    for eye in (left_eye, right_eye):
        assert eye.y_px < nose.y_px and abs(eye.x_px - nose.x_px) < 60 and eye.visible
    assert left_eye.x_px > nose.x_px > right_eye.x_px, "a person facing the camera has their left on the image's right"
    assert left_shoulder.x_px > 380 and right_shoulder.x_px < 150 and min(left_shoulder.y_px, right_shoulder.y_px) > 350
    assert found.landmarks_px.shape == (33, 3)
    assert found.box.x_min_px < right_shoulder.x_px and found.box.x_max_px > left_shoulder.x_px and found.box.y_min_px < 100
    again = model.detect(sample_image("grace_hopper.jpg"))
    assert again is not None and again.path is PosePath.TRACKING, "the next frame reuses the landmarks' ROI"
    assert np.hypot(again.keypoints[0].x_px - nose.x_px, again.keypoints[0].y_px - nose.y_px) < 5.0


def test_tracking_that_misses_the_callers_prior_is_dropped(model):
    """The track says where the actor is: a tracked person outside the predicted box is someone else."""
    photo = np.full((600, 1200, 3), 128, dtype=np.uint8)
    photo[:, :512] = sample_image("grace_hopper.jpg")
    model.reset()
    assert model.detect(photo) is not None
    elsewhere = BoundingBox(x_min_px=1000.0, y_min_px=300.0, x_max_px=1060.0, y_max_px=420.0)
    assert model.detect(photo, prior=elsewhere) is None, "nobody in or around the predicted box"
    assert model.detect(photo).path is PosePath.DETECTOR, "the tracking state went with it"


@pytest.mark.parametrize("image", ["photo", "noise", "blank"])
def test_no_person_is_no_detection(model, image):
    if image == "photo":
        rgb = sample_image("Minduka_Present_Blue_Pack.png")
    elif image == "noise":
        rgb = np.random.default_rng(3).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    else:
        rgb = np.full((480, 640, 3), 128, dtype=np.uint8)
    model.reset()
    assert model.detect(rgb) is None


@pytest.mark.parametrize(
    "rgb",
    [np.zeros((0, 0, 3), np.uint8), np.zeros((1, 1, 3), np.uint8), np.zeros((480, 640), np.float32), np.zeros((4, 4, 2), np.uint8)],
    ids=["empty", "one-pixel", "float", "two-channel"],
)
def test_odd_images_are_no_detection_not_an_error(model, rgb):
    assert model.detect(rgb) is None


def test_the_actor_at_5_m_on_renders(model, body):
    """About 145 px tall: at the edge of what the full-frame detector finds (about 160 px), the tiles find the rest."""
    for view in renders(body, 5.0, 3):
        model.reset()
        found = model.detect(view.color)
        assert found is not None and found.path in (PosePath.DETECTOR, PosePath.DETECTOR_CROP)
        assert keypoint_error_px(found, view) < KEYPOINT_ERROR_PX
        assert found.box_source is BoxSource.MASK and iou(found.box, box_from_mask(view.mask)) > 0.9


def test_the_actor_at_8_m_is_found_on_tiles_and_from_a_prior(model, body):
    """82-95 px tall in 480 rows: too small for the full-frame detector; the tiles find it, and a
    box predicted around it (the tracker's) gives the landmark model its crop directly."""
    spec = CameraPreset.D435.spec()
    for view in renders(body, 8.0, 3):
        truth = box_from_mask(view.mask)
        assert truth.y_max_px - truth.y_min_px < 100
        model.reset()
        found = model.detect(view.color)
        assert found is not None and found.path is PosePath.DETECTOR_CROP
        assert keypoint_error_px(found, view) < KEYPOINT_ERROR_PX and iou(found.box, truth) > 0.85
        prior = body_box(view.ground_xy_m, spec.intrinsics, view.world_from_camera, (spec.width_px, spec.height_px))
        assert prior is not None and iou(prior, truth) > 0.4
        model.reset()
        guided = model.detect(view.color, prior=prior)
        assert guided is not None and guided.path is PosePath.PRIOR
        assert keypoint_error_px(guided, view) < KEYPOINT_ERROR_PX


def test_a_small_prior_without_the_person_falls_back_to_the_detector_on_a_crop(model, body):
    view = renders(body, 8.0, 1)[0]
    spec = CameraPreset.D435.spec()
    prior = body_box(view.ground_xy_m, spec.intrinsics, view.world_from_camera, (spec.width_px, spec.height_px))
    shifted = BoundingBox(x_min_px=prior.x_min_px + 60, y_min_px=prior.y_min_px, x_max_px=prior.x_max_px + 60, y_max_px=prior.y_max_px)
    model.reset()
    found = model.detect(view.color, prior=shifted)
    assert found is not None and found.path in (PosePath.PRIOR, PosePath.DETECTOR_CROP)
    assert keypoint_error_px(found, view) < KEYPOINT_ERROR_PX


def test_a_missing_corrupt_or_foreign_model_file_is_one_clear_error(tmp_path):
    detector, landmark = blazepose.shipped_model_paths()
    with pytest.raises(PpacapError, match=r"missing\.onnx: no such BlazePose model file"):
        BlazePose(detector_path=tmp_path / "missing.onnx")
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(detector.read_bytes()[:5000])
    with pytest.raises(PpacapError, match=r"corrupt\.onnx: not a loadable ONNX model"):
        BlazePose(landmark_path=corrupt)
    with pytest.raises(PpacapError, match=r"pose_landmark_full\.onnx: not a BlazePose model: expected one input \[1, 224, 224, 3\]"):
        BlazePose(detector_path=landmark)


def test_detect_with_a_corrupt_shipped_model_is_an_error_line(tmp_path, monkeypatch):
    from test_cli import assert_clean_error, run

    corrupt = tmp_path / "pose_detection.onnx"
    corrupt.write_bytes(b"not a model")
    monkeypatch.setattr(blazepose, "shipped_model_paths", lambda: (corrupt, tmp_path / "pose_landmark_full.onnx"))
    result = run("detect", str(EXAMPLE), "--backend", "pose", "-o", str(tmp_path / "out.mcap"))
    assert_clean_error(result, "pose_detection.onnx: not a loadable ONNX model")
    assert not (tmp_path / "out.mcap").exists()


def test_detect_stage_with_pose_on_the_example_flight(tmp_path):
    """Every frame of the example flight (the actor about 110 px tall): found, boxes on the truth detector's."""
    from test_cli import run

    from ppacap.artifacts.container import read_messages

    assert run("detect", str(EXAMPLE), "--backend", "pose", "-o", str(tmp_path / "pose.mcap")).returncode == 0
    assert run("detect", str(EXAMPLE), "-o", str(tmp_path / "truth.mcap")).returncode == 0

    def boxes(path):
        return {m.decode().stamp_ns: m.decode() for m in read_messages(path, ["/actor/detection"])}

    pose, truth = boxes(tmp_path / "pose.mcap"), boxes(tmp_path / "truth.mcap")
    assert set(pose) == set(truth) and len(pose) > 20
    assert all(d.backend == "pose" and len(d.keypoints) == 17 for d in pose.values())
    assert np.median([iou(pose[s].bbox, truth[s].bbox) for s in truth]) > 0.9


def test_fly_with_pose_the_track_guides_the_detector(tmp_path, monkeypatch, body):
    """A short simulated flight with the pose detector: the actor found in (nearly) every frame, and
    from the second turn on the detector is given the track's predicted box, overlapping what it finds."""
    from ppacap.artifacts.container import read_messages
    from ppacap.live.config import FlightParams, FlyPlanner, LivePlanParams, SimCameraConfig
    from ppacap.live.flight import run_flight
    from ppacap.stages.perception import DetectBackend, DetectParams

    calls: list[tuple[BoundingBox | None, blazepose.PoseResult | None]] = []
    real_detect = BlazePose.detect

    def recording_detect(self, rgb, *, prior=None):
        found = real_detect(self, rgb, prior=prior)
        calls.append((prior, found))
        return found

    monkeypatch.setattr(BlazePose, "detect", recording_detect)
    params = FlightParams(
        camera=SimCameraConfig(duration_s=2.0, scenario="line", mesh_rate_hz=0.0), camera_preset=CameraPreset.D435_424,
        plan=LivePlanParams(planner=FlyPlanner.PPA_CUBOID), detector=DetectParams(backend=DetectBackend.POSE), seed=1,
    )  # fmt: skip
    summary = run_flight(params, tmp_path / "flight.mcap")
    detections = [m.decode() for m in read_messages(tmp_path / "flight.mcap", ["/actor/detection"])]
    assert len(calls) == summary.frames and len(detections) >= 0.9 * summary.frames
    assert all(d.backend == "pose" for d in detections)
    assert calls[0][0] is None, "no track yet on the first frame"
    guided = [(prior, found) for prior, found in calls[2:] if found is not None]
    assert guided and all(prior is not None and iou(prior, found.box) > 0.3 for prior, found in guided)
