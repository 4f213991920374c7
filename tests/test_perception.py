"""Perception: truth detection, ground localization, the heading MLP and the Kalman tracker."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from conftest import EXAMPLE
from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.errors import PpacapError
from ppacap.geometry.transforms import Transform, camera_pose, transform_from_pose, yaw_from_matrix
from ppacap.geometry.transforms import wrap_angle as wrap
from ppacap.messages.foxglove import CameraCalibration, FrameTransforms
from ppacap.messages.ppacap import ActorObservation, BoundingBox, Detection, Keypoint2D, TrackStatus, YawSource
from ppacap.perception.heading import (
    HeadingModel,
    TrainHeadingParams,
    features,
    shipped_model_path,
    simulate_keypoints,
    swap_left_right,
    train_heading,
)
from ppacap.perception.localize import BoxEdge, ground_point, localize_box
from ppacap.perception.track import Tracker, TrackParams
from ppacap.pipeline.cache import CacheStore
from ppacap.pipeline.frames import Frame, frame_processor
from ppacap.pipeline.runner import run_stage
from ppacap.stages.perception import DETECT, HEADING, LOCALIZE, TRACK, DetectParams, HeadingParams, LocalizeParams

K = np.array([[460.0, 0.0, 320.0], [0.0, 460.0, 240.0], [0.0, 0.0, 1.0]])


def _observation(stamp_ns: int, x: float, y: float, yaw: float | None = None, sigma_m: float = 0.1) -> ActorObservation:
    return ActorObservation(
        stamp_ns=stamp_ns, x_m=x, y_m=y, covariance_xy_m2=[sigma_m**2, 0.0, 0.0, sigma_m**2],
        yaw_rad=0.0 if yaw is None else yaw, yaw_variance_rad2=0.0 if yaw is None else 0.1**2,
        yaw_source=YawSource.NONE if yaw is None else YawSource.MLP,
    )  # fmt: skip


@settings(max_examples=60, deadline=None)
@given(x=st.floats(-5, 5), y=st.floats(-5, 5), height=st.floats(1.0, 6.0), distance=st.floats(2.0, 12.0), azimuth=st.floats(-3.1, 3.1))
def test_ground_point_inverts_the_projection(x, y, height, distance, azimuth):
    eye = np.array([x + distance * math.cos(azimuth), y + distance * math.sin(azimuth), height])
    pose = camera_pose(eye, np.array([x, y, 0.8]))
    camera = np.linalg.inv(pose) @ np.array([x, y, 0.0, 1.0])
    pixel = K[:2, :2] @ (camera[:2] / camera[2]) + K[:2, 2]
    np.testing.assert_allclose(ground_point(pixel, K, pose), [x, y], atol=1e-9)


def test_localize_box_places_the_foot_point_and_grows_uncertain_with_range():
    near, far = (camera_pose(np.array([d, 0.0, 2.0]), np.array([0.0, 0.0, 0.8])) for d in (4.0, 10.0))
    results = []
    for pose in (near, far):
        camera = np.linalg.inv(pose) @ np.array([0.0, 0.0, 0.0, 1.0])
        u, v = K[:2, :2] @ (camera[:2] / camera[2]) + K[:2, 2]
        box = BoundingBox(x_min_px=u - 20, y_min_px=v - 200, x_max_px=u + 20, y_max_px=v)
        xy, covariance = localize_box(box, K, pose, pixel_sigma_px=2.0, depth_offset_m=0.1, floor_sigma_m=0.05)
        np.testing.assert_allclose(xy, [-0.1, 0.0], atol=1e-9)  # 10 cm beyond the foot point, away from the camera
        results.append(covariance)
    assert results[1][0, 0] > 4 * results[0][0, 0], "range uncertainty grows faster than linearly"
    high = camera_pose(np.array([4.0, 0.0, 2.0]), np.array([0.0, 0.0, 5.0]))  # looking up: no ground
    assert (
        localize_box(
            BoundingBox(x_min_px=300, y_min_px=0, x_max_px=340, y_max_px=10), K, high, pixel_sigma_px=2, depth_offset_m=0, floor_sigma_m=0
        )
        is None
    )


def test_a_box_with_its_feet_out_of_view_is_localized_from_the_head():
    """The drone close above the actor: the feet fall below the image, so the box ends at its
    bottom edge; localizing that edge as the feet would put the actor too far away."""
    pose = camera_pose(np.array([3.0, 0.0, 3.9]), np.array([0.0, 0.0, 1.7]))
    camera = np.linalg.inv(pose) @ np.array([0.0, 0.0, 1.7, 1.0])
    u, v = K[:2, :2] @ (camera[:2] / camera[2]) + K[:2, 2]
    assert 0 < v < 480
    box = BoundingBox(x_min_px=u - 30, y_min_px=v, x_max_px=u + 30, y_max_px=480.0)
    common = {"pixel_sigma_px": 2.0, "depth_offset_m": 0.0, "floor_sigma_m": 0.05}
    feet = localize_box(box, K, pose, **common)
    head = localize_box(box, K, pose, **common, edge=BoxEdge.HEAD, head_height_m=1.7, head_sigma_m=0.15)
    assert feet is not None and head is not None
    np.testing.assert_allclose(head[0], [0.0, 0.0], atol=1e-9)
    assert np.linalg.norm(feet[0]) > 1.0, "the image's edge read as the feet puts the actor more than a metre off"
    assert head[1][0, 0] > feet[1][0, 0], "the head's height is uncertain, so is where it puts the actor"

    calibration = CameraCalibration(width=640, height=480, K=K.ravel().tolist(), P=[0.0] * 12, R=[0.0] * 9, D=[])
    detection = Detection(stamp_ns=1, frame_id="camera", bbox=box, score=1.0, keypoints=[Keypoint2D()] * 17, backend="truth")
    tf = FrameTransforms(
        transforms=[Transform(pose, dst="world", src="drone").to_message(1), Transform(np.eye(4), dst="drone", src="camera").to_message(1)]
    )
    frame = Frame(1, {topics.DETECTION: detection, topics.CALIBRATION: calibration, topics.TF: tf})
    localize = frame_processor(LOCALIZE, LocalizeParams())
    (observation,) = [e.message for e in localize.on_frame(frame)]
    np.testing.assert_allclose([observation.x_m, observation.y_m], [-0.1, 0.0], atol=1e-6)  # 10 cm beyond, away from the camera
    frame.messages[topics.DETECTION] = detection.model_copy(update={"bbox": box.model_copy(update={"y_min_px": 0.0})})
    assert localize.on_frame(frame) == [], "cut at both ends: no observation"


def test_tracker_crosses_plus_minus_pi_without_a_jump():
    tracker = Tracker(TrackParams())
    yaws = []
    for i in range(60):
        truth_yaw = wrap(math.pi - 0.3 + 0.01 * i)  # turns through +pi into -pi
        track = tracker.step(i * 66_666_667, _observation(i * 66_666_667, 0.0, 0.0, truth_yaw))
        yaws.append(track.state[2])
        assert abs(wrap(track.state[2] - truth_yaw)) < 0.15
    steps = np.abs([wrap(b - a) for a, b in itertools.pairwise(yaws)])
    assert steps.max() < 0.1 and min(yaws) < -2.9 and max(yaws) > 2.9


def test_tracker_gates_outliers_coasts_and_is_lost_then_restarts():
    params = TrackParams(lost_after=5)
    tracker = Tracker(params)
    dt = 66_666_667
    for i in range(20):
        track = tracker.step(i * dt, _observation(i * dt, 0.07 * i, 0.0))
    assert track.status is TrackStatus.TRACKING
    speed = math.hypot(track.state[3], track.state[4])
    assert speed == pytest.approx(1.05, abs=0.15)
    assert abs(wrap(track.state[2])) < 0.2, "walking along +x: the velocity direction gives the heading"
    outlier = tracker.step(20 * dt, _observation(20 * dt, 10.0, 10.0))
    assert outlier.status is TrackStatus.COASTING and outlier.missed_updates == 1 and outlier.state[0] < 2.0
    broken = _observation(21 * dt, 0.0, 0.0).model_copy(update={"x_m": math.nan})  # as a live source could hand over
    nan = tracker.step(21 * dt, broken)
    assert nan.status is TrackStatus.COASTING and all(math.isfinite(v) for v in nan.state)
    for i in range(22, 26):
        track = tracker.step(i * dt, None)
    assert track.status is TrackStatus.LOST
    restarted = tracker.step(26 * dt, _observation(26 * dt, 10.0, 10.0))
    assert restarted.status is TrackStatus.TRACKING and restarted.state[:2] == [10.0, 10.0]


def test_the_track_keeps_an_actor_that_stops_turns_and_walks_off():
    """The simulator's stop-and-turn walker stops dead and walks off at 1 m/s at right angles. The
    gate must not shut it out: with the acceleration noise of 0.7 m/s^2 it rejected 15 of these
    observations and lagged by 0.35 m (in a flight, 14 rejections in a row and 0.84 m)."""
    from ppacap.sim.path import ActorPath, Scenario

    rejected, errors = 0, []
    for seed in range(3):
        path = ActorPath.build(Scenario.STOP_AND_TURN, duration_s=30.0, seed=seed)
        rng = np.random.default_rng(seed)
        tracker = Tracker(TrackParams())
        for i in range(450):
            stamp_ns = i * 66_666_667
            truth = path.state(stamp_ns / 1e9).xy_m
            x, y = truth + rng.normal(0.0, 0.1, 2)
            track = tracker.step(stamp_ns, _observation(stamp_ns, float(x), float(y)))
            rejected += track.missed_updates > 0
            errors.append(math.hypot(track.state[0] - truth[0], track.state[1] - truth[1]))
    assert rejected <= 5, f"{rejected} of 1350 true observations rejected"
    assert max(errors) < 0.3


def test_shipped_heading_model_loads_and_a_wrong_file_is_refused(tmp_path):
    model = HeadingModel.load()
    assert model.report["held_out_mean_abs_error_deg"] < 10
    assert shipped_model_path().stat().st_size < 200_000
    bogus = tmp_path / "bogus.npz"
    bogus.write_bytes(b"not a model")
    with pytest.raises(PpacapError, match="cannot read"):
        HeadingModel.load(bogus)
    other = tmp_path / "other.npz"
    np.savez(other, format=np.array("something else"))
    with pytest.raises(PpacapError, match="not a ppacap heading model"):
        HeadingModel.load(other)


def _weights_of_format(path, format_name: str) -> None:
    """The shipped weights saved under another format name (same shapes, so only the name can tell)."""
    with np.load(shipped_model_path(), allow_pickle=False) as data:
        np.savez(path, **{name: data[name] for name in data.files if name != "format"}, format=np.array(format_name))


def test_heading_weights_of_the_old_input_format_are_refused(tmp_path):
    """Format /1 flagged keypoints 'not occluded': its weights would read today's inputs wrongly."""
    old = tmp_path / "old.npz"
    _weights_of_format(old, "ppacap.heading-mlp/1")
    with pytest.raises(PpacapError, match=r"format ppacap.heading-mlp/1, this ppacap reads ppacap.heading-mlp/2 .*retrain"):
        HeadingModel.load(old)


def test_heading_stage_refuses_old_weights_through_the_cli(tmp_path):
    from test_cli import assert_clean_error, run

    from ppacap.artifacts.container import RecordingWriter
    from ppacap.messages.ppacap import Detection

    old = tmp_path / "old.npz"
    _weights_of_format(old, "ppacap.heading-mlp/1")
    box = BoundingBox(x_min_px=100, y_min_px=50, x_max_px=160, y_max_px=250)
    with RecordingWriter(tmp_path / "det.mcap") as writer:
        writer.write(topics.DETECTION, Detection(stamp_ns=1, frame_id="camera", bbox=box, score=1.0, keypoints=[Keypoint2D()] * 17))
    with RecordingWriter(tmp_path / "loc.mcap") as writer:
        writer.write(topics.ACTOR_OBSERVATION, _observation(1, 1.0, 2.0))
    out = tmp_path / "head.mcap"
    result = run("heading", str(EXAMPLE), str(tmp_path / "det.mcap"), str(tmp_path / "loc.mcap"), "--model", str(old), "-o", str(out))
    assert_clean_error(result, "heading-mlp/1")
    assert not out.exists()


IMAGE = (640, 480)


def test_heading_features_refuse_too_few_or_nan_keypoints():
    box = BoundingBox(x_min_px=100, y_min_px=50, x_max_px=160, y_max_px=250)
    few = [Keypoint2D(x_px=120 if i < 3 else -5.0, y_px=100, score=1, visible=True) for i in range(17)]
    assert features(few, box, image_size=IMAGE) is None, "3 keypoints in the image"
    nan = [Keypoint2D.model_construct(x_px=math.nan, y_px=100.0, score=1.0, visible=True) for _ in range(17)]
    assert features(nan, box, image_size=IMAGE) is None
    fine = [Keypoint2D(x_px=120 + i, y_px=60 + 10 * i, score=1, visible=True) for i in range(17)]
    x = features(fine, box, image_size=IMAGE)
    assert x.shape == (51,) and np.all(np.isfinite(x))


def test_heading_features_read_positions_not_visibility():
    """A keypoint flagged invisible (occluded, low confidence) enters with its position; one outside the image does not."""
    box = BoundingBox(x_min_px=100, y_min_px=50, x_max_px=160, y_max_px=250)
    seen = [Keypoint2D(x_px=110 + 2 * i, y_px=60 + 10 * i, score=1, visible=True) for i in range(17)]
    hidden = [k.model_copy(update={"visible": False, "score": 0.0}) for k in seen]
    assert np.array_equal(features(hidden, box, image_size=IMAGE), features(seen, box, image_size=IMAGE))
    x = features(seen, box, image_size=IMAGE)
    assert np.all(x[34:] == 1.0) and x[0] == pytest.approx((110 - 130) / 200) and x[1] == pytest.approx((60 - 150) / 200)
    cut = features(seen, box, image_size=(640, 200))
    outside = [i for i, k in enumerate(seen) if k.y_px >= 200]
    assert outside and np.all(cut[34 + np.array(outside)] == 0.0) and np.all(cut[2 * outside[0] : 2 * outside[0] + 2] == 0.0)
    assert np.all(cut[34 : 34 + outside[0]] == 1.0)


def _heading_errors_deg(examples) -> np.ndarray:
    return np.degrees(
        np.abs([wrap(a - b) for a, b in zip(HeadingModel.load().relative_heading(examples.features()), examples.heading_rad, strict=True)])
    )


def test_shipped_heading_model_on_fresh_simulated_keypoints(body):
    """Held-out views (another seed) with every keypoint in the image an input, occluded or not, as
    a real detector reports them: accurate from the front, side and back alike."""
    examples = simulate_keypoints(TrainHeadingParams(samples=1500, shapes=1, poses_per_shape=8, seed=123))
    assert examples.unoccluded.mean() < 0.9, "the views hide keypoints behind the body (14 % here)"
    error = _heading_errors_deg(examples)
    assert error.mean() < 5.5 and np.median(error) < 4.5, "the /1 weights (occlusion flags) give 7.1 and 5.5 here"
    theta = np.degrees(np.abs(examples.heading_rad))
    for view, chosen in {"back": theta < 45, "side": (theta >= 45) & (theta <= 135), "front": theta > 135}.items():
        assert chosen.sum() > 100 and np.median(error[chosen]) < 5.5, view


def test_left_right_swaps_exchange_whole_pairs_of_the_chosen_examples():
    uv = np.arange(4 * 17 * 2, dtype=float).reshape(4, 17, 2)
    flags = np.tile(np.arange(17) % 2 == 0, (4, 1))
    swapped_uv, swapped_flags = uv.copy(), flags.copy()
    swap_left_right([swapped_uv, swapped_flags], rate=1.0, rng=np.random.default_rng(0))
    pairs = [(1, 2), (3, 4), (7, 8), (9, 10), (13, 14), (15, 16)]
    for left, right in pairs:
        assert np.array_equal(swapped_uv[:, left], uv[:, right]) and np.array_equal(swapped_uv[:, right], uv[:, left])
        assert np.array_equal(swapped_flags[:, left], flags[:, right])
    kept = [0, 5, 6, 11, 12]  # nose, shoulders and hips: a torso swap is a whole-body swap, not trained
    assert np.array_equal(swapped_uv[:, kept], uv[:, kept])
    untouched = uv.copy()
    swap_left_right([untouched], rate=0.0, rng=np.random.default_rng(0))
    assert np.array_equal(untouched, uv)


def test_train_heading_is_seeded_and_reproducible(tmp_path, body):
    params = TrainHeadingParams(samples=1000, shapes=1, poses_per_shape=8, epochs=2, seed=5)
    first, second = train_heading(params), train_heading(params)
    for (w1, b1), (w2, b2) in zip(first.layers, second.layers, strict=True):
        assert np.array_equal(w1, w2) and np.array_equal(b1, b2)
    first.save(tmp_path / "m.npz")
    assert HeadingModel.load(tmp_path / "m.npz").report == first.report


def test_perception_chain_on_the_example_flight(tmp_path):
    """detect -> localize -> heading -> track on the simulated example, scored against the truth."""
    cache = CacheStore(tmp_path / "c")
    run_stage(DETECT, DetectParams(), [EXAMPLE], tmp_path / "det.mcap", cache=cache)
    run_stage(LOCALIZE, LocalizeParams(), [EXAMPLE, tmp_path / "det.mcap"], tmp_path / "loc.mcap", cache=cache)
    run_stage(HEADING, HeadingParams(), [EXAMPLE, tmp_path / "det.mcap", tmp_path / "loc.mcap"], tmp_path / "head.mcap", cache=cache)
    run_stage(TRACK, TrackParams(), [EXAMPLE, tmp_path / "head.mcap"], tmp_path / "track.mcap", cache=cache)
    truth = {}
    for raw in ArtifactReader(EXAMPLE).messages([topics.ACTOR_TRUTH]):
        m = transform_from_pose(raw.decode().world_from_actor)
        truth[raw.log_time_ns] = (m[0, 3], m[1, 3], float(yaw_from_matrix(m[:3, :3])))
    detections = [r.decode() for r in ArtifactReader(tmp_path / "det.mcap").messages([topics.DETECTION])]
    assert len(detections) == len(truth) and all(sum(k.visible for k in d.keypoints) >= 8 for d in detections)
    overlays = list(ArtifactReader(tmp_path / "det.mcap").messages([topics.DETECTION_OVERLAY]))
    assert len(overlays) == len(detections)
    tracks = [r.decode() for r in ArtifactReader(tmp_path / "track.mcap").messages([topics.ACTOR_TRACK])]
    assert len(tracks) == len(truth)
    position = [math.hypot(t.state[0] - truth[t.stamp_ns][0], t.state[1] - truth[t.stamp_ns][1]) for t in tracks]
    yaw = [abs(math.degrees(wrap(t.state[2] - truth[t.stamp_ns][2]))) for t in tracks]
    assert math.sqrt(np.mean(np.square(position))) < 0.25 and np.mean(yaw) < 15.0


def test_process_noise_is_filterpys_white_noise_model():
    from filterpy.common import Q_discrete_white_noise

    from ppacap.perception.track import process_noise

    params = TrackParams(accel_sigma_mps2=0.6, yaw_accel_sigma_radps2=1.7)
    q = process_noise(0.07, params)
    for axis, sigma in ((0, 0.6), (1, 0.6), (2, 1.7)):
        index = [axis, axis + 3]
        np.testing.assert_allclose(q[np.ix_(index, index)], Q_discrete_white_noise(dim=2, dt=0.07, var=sigma**2), rtol=1e-12)
    assert np.count_nonzero(q) == 12
