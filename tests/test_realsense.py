"""The RealSense backend plays recordings written here with pyrealsense2's software device.

``write_recording`` records a synthetic two-sensor device (known colour, depth, depth units and
intrinsics) with ``rs.recorder``: the installed SDK writes rosbag2 (``.db3``). The ROS1 ``.bag``
in tests/data is the same function's output (ROS1_FRAMES frames) under pyrealsense2 2.54, whose
recorder still writes ROS1, so both container formats are played.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from ppacap import topics
from ppacap.artifacts.container import RecordingWriter, read_messages
from ppacap.backends.camera import CameraBackend, CameraEnded
from ppacap.backends.realsense import RealSenseCamera, _Clock, calibration_from_intrinsics, capture_from_arrays
from ppacap.errors import PpacapError
from ppacap.messages.foxglove import CameraCalibration, CompressedImage
from ppacap.messages.images import decode_color, decode_depth

WIDTH_PX, HEIGHT_PX, RATE_HZ = 32, 24, 15
DEPTH_UNIT_M = 0.0005
"""Not the SDK's default 1 mm, so a missing depth scale shows."""
FIRST_DEVICE_MS = 5000.0
COLOR_K = (28.0, 29.0, 15.5, 11.25)
"""fx, fy, ppx, ppy of both streams (pixels)."""
COLOR_D = [0.01, -0.002, 0.0005, -0.0003, 0.0001]
ROS1_BAG = Path(__file__).parent / "data" / "realsense-ros1.bag"
ROS1_FRAMES = 4
GENERATED_FRAMES = 6


def known_color_rgb(index: int) -> np.ndarray:
    """(H, W, 3) uint8: red along x, green along y, blue 40 + 30 * index (which identifies the frame)."""
    y, x = np.mgrid[:HEIGHT_PX, :WIDTH_PX]
    return np.stack([8 * x, 10 * y, np.full_like(x, 40 + 30 * index)], axis=-1).astype(np.uint8)


def known_depth_raw(index: int) -> np.ndarray:
    """(H, W) uint16 depth units: four constant quadrants, the top-left one without readings."""
    raw = np.empty((HEIGHT_PX, WIDTH_PX), np.uint16)
    top, left = slice(None, HEIGHT_PX // 2), slice(None, WIDTH_PX // 2)
    bottom, right = slice(HEIGHT_PX // 2, None), slice(WIDTH_PX // 2, None)
    raw[top, left] = 0
    raw[top, right] = 2000 + 100 * index
    raw[bottom, left] = 3000 + 100 * index
    raw[bottom, right] = 5000 + 100 * index
    return raw


def known_depth_m(index: int) -> np.ndarray:
    depth_m = known_depth_raw(index) * DEPTH_UNIT_M
    depth_m[depth_m == 0] = np.nan
    return depth_m


def interior() -> np.ndarray:
    """Pixels 2 px or more from the quadrant borders and 1 px from the image edge.

    The SDK's SSE alignment (2.59) moves some pixels by one and leaves holes even between
    identical intrinsics, so depth is compared away from edges, and holes are allowed.
    """
    y, x = np.mgrid[:HEIGHT_PX, :WIDTH_PX]
    away = (np.abs(x - (WIDTH_PX / 2 - 0.5)) > 2.5) & (np.abs(y - (HEIGHT_PX / 2 - 0.5)) > 2.5)
    return away & (x >= 1) & (x <= WIDTH_PX - 2) & (y >= 1) & (y <= HEIGHT_PX - 2)


def write_recording(rs, path: Path, frames: int, *, color_format: str = "rgb8", depth: bool = True) -> None:
    """Record ``frames`` frames of a synthetic D400 (colour, and depth aligned 1:1) at RATE_HZ, in real time."""

    def stream(kind, uid: int, fmt, bpp: int, model, coeffs: list[float]):
        intrinsics = rs.intrinsics()
        intrinsics.width, intrinsics.height = WIDTH_PX, HEIGHT_PX
        intrinsics.fx, intrinsics.fy, intrinsics.ppx, intrinsics.ppy = COLOR_K
        intrinsics.model, intrinsics.coeffs = model, coeffs
        video = rs.video_stream()
        video.type, video.index, video.uid, video.fmt, video.bpp = kind, 0, uid, fmt, bpp
        video.width, video.height, video.fps, video.intrinsics = WIDTH_PX, HEIGHT_PX, RATE_HZ, intrinsics
        return video

    device = rs.software_device()
    color_sensor = device.add_sensor("RGB Camera")
    channels = {"rgb8": 3, "bgr8": 3}[color_format]
    color_video = stream(rs.stream.color, 1, getattr(rs.format, color_format), channels, rs.distortion.brown_conrady, COLOR_D)
    color_profile = color_sensor.add_video_stream(color_video).as_video_stream_profile()
    sensors = [(color_sensor, color_profile, lambda i: known_color_rgb(i)[..., :: 1 if color_format == "rgb8" else -1])]
    if depth:
        depth_sensor = device.add_sensor("Stereo Module")
        depth_sensor.add_read_only_option(rs.option.depth_units, DEPTH_UNIT_M)
        depth_video = stream(rs.stream.depth, 0, rs.format.z16, 2, rs.distortion.none, [0.0] * 5)
        depth_profile = depth_sensor.add_video_stream(depth_video).as_video_stream_profile()
        identity = rs.extrinsics()
        identity.rotation, identity.translation = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 0.0]
        depth_profile.register_extrinsics_to(color_profile, identity)
        sensors.insert(0, (depth_sensor, depth_profile, known_depth_raw))
    recorder = rs.recorder(str(path), device)
    for sensor, profile, _ in sensors:
        sensor.open(profile)
        sensor.start(lambda frame: None)
    pixels_alive = []  # the SDK may write a frame after on_video_frame returns; its pixels must outlive that
    for index in range(frames):
        for sensor, profile, pixels_of in sensors:
            pixels = np.ascontiguousarray(pixels_of(index))
            pixels_alive.append(pixels)
            frame = rs.software_video_frame()
            frame.pixels = pixels
            frame.bpp = pixels.itemsize * (pixels.shape[2] if pixels.ndim == 3 else 1)
            frame.stride = WIDTH_PX * frame.bpp
            frame.timestamp = FIRST_DEVICE_MS + index * 1000.0 / RATE_HZ
            frame.domain = rs.timestamp_domain.hardware_clock
            frame.frame_number = index
            frame.profile = profile
            sensor.on_video_frame(frame)
        time.sleep(1.0 / RATE_HZ)  # real-time playback follows the recording's arrival times
    for sensor, _, _ in sensors:
        sensor.stop()
        sensor.close()
    recorder.pause()
    del recorder


@pytest.fixture(scope="module")
def rs():
    from ppacap.backends.realsense import _pyrealsense2

    return _pyrealsense2()  # a dev install has the realsense extra


@pytest.fixture(scope="module")
def generated(rs, tmp_path_factory) -> Path:
    # Newer SDK recorders (2.59) insist on .db3; older ones write ROS1 whatever the name, and read it back.
    path = tmp_path_factory.mktemp("realsense") / "synthetic.db3"
    write_recording(rs, path, GENERATED_FRAMES)
    return path


@pytest.fixture(params=["generated", "ros1"])
def recording(request) -> tuple[Path, int, int]:
    """A recording of known frames, written now (.db3) or the ROS1 .bag in tests/data.

    (path, frames, the first frame sure to play): the SDK's rosbag2 playback (2.59) at times
    loses the frames of its first ~130 ms, at random, in real time or not; ROS1 playback does not.
    """
    if request.param == "ros1":
        request.getfixturevalue("rs")
        return ROS1_BAG, ROS1_FRAMES, 0
    return request.getfixturevalue("generated"), GENERATED_FRAMES, 3


def frame_index(rgb: np.ndarray) -> int:
    return round((float(rgb[..., 2].mean()) - 40) / 30)


def assert_color_close(rgb: np.ndarray, index: int) -> None:
    error = np.abs(rgb.astype(int) - known_color_rgb(index))
    assert rgb.shape == (HEIGHT_PX, WIDTH_PX, 3)
    assert error.mean() < 3 and np.percentile(error, 99) <= 16, "colour differs beyond JPEG error"


def assert_depth_close(depth_m: np.ndarray, index: int) -> None:
    known = known_depth_m(index)
    inside = interior()
    assert depth_m.shape == (HEIGHT_PX, WIDTH_PX)
    assert np.isnan(depth_m[inside & np.isnan(known)]).all()
    readable = inside & ~np.isnan(known)
    read = readable & np.isfinite(depth_m)
    assert read.sum() >= 0.85 * readable.sum()
    np.testing.assert_allclose(depth_m[read], known[read], atol=1e-3)


def play(path: Path) -> tuple[RealSenseCamera, list]:
    """Every capture of a recording to its end, with the camera (still open)."""
    camera = RealSenseCamera(path)
    captures = []
    try:
        while True:
            stamp_ns = camera.wait(timeout_s=2.0)
            assert stamp_ns is not None, "a recording timed out before its end"
            capture = camera.capture(np.eye(4))
            assert capture.stamp_ns == stamp_ns
            captures.append(capture)
    except CameraEnded:
        return camera, captures


def test_a_recording_plays_as_its_known_frames(recording):
    path, frames, sure_from = recording
    camera, captures = play(path)
    with camera:
        assert isinstance(camera, CameraBackend)
        assert (camera.width_px, camera.height_px, camera.rate_hz) == (WIDTH_PX, HEIGHT_PX, RATE_HZ)
        started = time.monotonic()
        with pytest.raises(CameraEnded):
            camera.wait(timeout_s=600.0)
        assert time.monotonic() - started < 300.0, "the end of the recording waited out the timeout"

    indices = []
    for capture in captures:
        messages = dict(capture.messages)
        assert list(messages) == [topics.CALIBRATION, topics.COLOR]
        rgb = decode_color(messages[topics.COLOR])
        indices.append(frame_index(rgb))
        assert_color_close(rgb, indices[-1])
        calibration = messages[topics.CALIBRATION]
        assert calibration.timestamp.to_ns() == messages[topics.COLOR].timestamp.to_ns() == capture.stamp_ns
        assert calibration.frame_id == messages[topics.COLOR].frame_id == "camera"
    assert indices == sorted(set(indices)) and set(range(sure_from, frames)) <= set(indices) <= set(range(frames))

    fx, fy, ppx, ppy = COLOR_K
    np.testing.assert_allclose(calibration.K, [fx, 0, ppx, 0, fy, ppy, 0, 0, 1])
    np.testing.assert_allclose(calibration.P, [fx, 0, ppx, 0, 0, fy, ppy, 0, 0, 0, 1, 0])
    np.testing.assert_allclose(calibration.D, COLOR_D, rtol=1e-6)
    assert (calibration.distortion_model, calibration.width, calibration.height) == ("plumb_bob", WIDTH_PX, HEIGHT_PX)

    stamps_ns = np.array([capture.stamp_ns for capture in captures])
    assert 0 <= stamps_ns[0] < 5e9
    assert (np.diff(stamps_ns) > 0).all()
    np.testing.assert_allclose(np.diff(stamps_ns), np.diff(indices) * 1e9 / RATE_HZ, atol=1e3)  # the device clock


def test_record_writes_color_depth_and_calibration(recording, tmp_path):
    path, _, _ = recording
    camera, captures = play(path)
    camera.close()
    out = tmp_path / "frames.mcap"
    with RecordingWriter(out) as writer:
        for capture in captures:
            capture.write(writer)
    by_topic: dict[str, list] = {}
    for raw in read_messages(out):
        by_topic.setdefault(raw.topic, []).append((raw.log_time_ns, raw.decode()))
    stamps_ns = [capture.stamp_ns for capture in captures]
    assert set(by_topic) == {topics.COLOR, topics.DEPTH, topics.CALIBRATION}
    for topic, written in by_topic.items():
        assert [stamp_ns for stamp_ns, _ in written] == stamps_ns, topic
    for (_, color), (_, depth) in zip(by_topic[topics.COLOR], by_topic[topics.DEPTH]):
        assert isinstance(depth, CompressedImage) and (depth.format, depth.frame_id) == ("png", "camera")
        assert_depth_close(decode_depth(depth), frame_index(decode_color(color)))
    assert all(isinstance(message, CameraCalibration) for _, message in by_topic[topics.CALIBRATION])


def test_a_bgr_recording_gives_rgb(rs, tmp_path):
    path = tmp_path / "bgr.db3"
    write_recording(rs, path, 5, color_format="bgr8")
    camera, captures = play(path)
    camera.close()
    assert len(captures) >= 2
    for capture in captures:
        rgb = decode_color(dict(capture.messages)[topics.COLOR])
        assert_color_close(rgb, frame_index(rgb))


def test_a_recording_without_depth_is_refused(rs, tmp_path):
    path = tmp_path / "color-only.db3"
    write_recording(rs, path, 1, depth=False)
    with pytest.raises(PpacapError, match="has no depth stream"):
        RealSenseCamera(path)


def assert_one_line(error: pytest.ExceptionInfo, path: Path, phrase: str) -> None:
    message = str(error.value)
    assert "\n" not in message and message.startswith(str(path)) and phrase in message, message


def test_a_missing_recording_is_a_one_line_error(rs, tmp_path):
    path = tmp_path / "missing.bag"
    with pytest.raises(PpacapError) as error:
        RealSenseCamera(path)
    assert_one_line(error, path, "no such file")


@pytest.mark.parametrize("name", ["garbage.bag", "garbage.db3", "empty.bag"])
def test_a_file_that_is_not_a_recording_is_a_one_line_error(rs, tmp_path, name):
    path = tmp_path / name
    path.write_bytes(b"" if name.startswith("empty") else np.random.default_rng(0).bytes(4096))
    with pytest.raises(PpacapError) as error:
        RealSenseCamera(path)
    assert_one_line(error, path, "not a RealSense recording (")


def test_a_directory_is_not_a_recording(rs, tmp_path):
    with pytest.raises(PpacapError) as error:
        RealSenseCamera(tmp_path)
    assert_one_line(error, tmp_path, "not a RealSense recording")


def test_live_camera_errors_are_one_line(rs):
    with pytest.raises(PpacapError, match=r"^no RealSense camera (is connected$|with serial no-such-serial \(connected: )") as error:
        RealSenseCamera(serial="no-such-serial")
    assert "\n" not in str(error.value)
    with pytest.raises(PpacapError, match="whole frame rate"):
        RealSenseCamera(rate_hz=14.5)
    with pytest.raises(PpacapError, match="serial number selects a live camera"):
        RealSenseCamera(ROS1_BAG, serial="123")


def test_without_pyrealsense2_the_error_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrealsense2", None)
    with pytest.raises(PpacapError, match=r"^the realsense camera needs pyrealsense2: pip install 'ppacap\[realsense\]'$"):
        RealSenseCamera()


def intrinsics(model: str, coeffs: list[float]) -> SimpleNamespace:
    return SimpleNamespace(
        width=640, height=480, fx=600.0, fy=601.0, ppx=320.5, ppy=240.25, model=SimpleNamespace(name=model), coeffs=coeffs
    )


@pytest.mark.parametrize(
    ("model", "coeffs", "distortion_model", "d"),
    [
        ("brown_conrady", [0.1, -0.2, 0.01, 0.02, 0.3], "plumb_bob", [0.1, -0.2, 0.01, 0.02, 0.3]),
        ("none", [0.1, 0.0, 0.0, 0.0, 0.0], "plumb_bob", [0.0] * 5),
        ("inverse_brown_conrady", [0.0] * 5, "plumb_bob", [0.0] * 5),
        ("inverse_brown_conrady", [0.1, 0.0, 0.0, 0.0, 0.0], "inverse_brown_conrady", [0.1, 0.0, 0.0, 0.0, 0.0]),
        ("kannala_brandt4", [0.1, 0.2, 0.3, 0.4, 0.0], "kannala_brandt", [0.1, 0.2, 0.3, 0.4]),
    ],
)
def test_calibration_from_intrinsics(model, coeffs, distortion_model, d):
    calibration = calibration_from_intrinsics(intrinsics(model, coeffs), stamp_ns=1_500_000_000)
    assert calibration.K == [600.0, 0.0, 320.5, 0.0, 601.0, 240.25, 0.0, 0.0, 1.0]
    assert calibration.P == [600.0, 0.0, 320.5, 0.0, 0.0, 601.0, 240.25, 0.0, 0.0, 0.0, 1.0, 0.0]
    assert (calibration.width, calibration.height, calibration.frame_id) == (640, 480, "camera")
    assert (calibration.distortion_model, calibration.D) == (distortion_model, d)
    assert calibration.timestamp.to_ns() == 1_500_000_000


def test_capture_from_arrays_records_what_it_was_given(tmp_path):
    calibration = calibration_from_intrinsics(intrinsics("brown_conrady", [0.0] * 5), stamp_ns=0)
    rgb = np.zeros((480, 640, 3), np.uint8)
    rgb[:, 320:] = (200, 30, 90)
    depth_m = np.full((480, 640), 2.5, np.float32)
    depth_m[:10] = 0.0
    capture = capture_from_arrays(rgb, depth_m, calibration, 42_000_000)
    assert capture.stamp_ns == 42_000_000 and capture.actor_fraction is None
    assert dict(capture.messages)[topics.CALIBRATION].timestamp.to_ns() == 42_000_000
    with RecordingWriter(tmp_path / "one.mcap") as writer:
        capture.write(writer)
    written = {raw.topic: raw for raw in read_messages(tmp_path / "one.mcap")}
    assert {raw.log_time_ns for raw in written.values()} == {42_000_000}
    assert np.abs(decode_color(written[topics.COLOR].decode()).astype(int) - rgb).mean() < 1
    depth = decode_depth(written[topics.DEPTH].decode())
    assert np.isnan(depth[:10]).all() and np.allclose(depth[10:], 2.5)


def test_clock_follows_the_device_and_re_anchors_when_it_steps_back():
    clock = _Clock(start_ns=time.monotonic_ns())
    first_ns = clock.stamp_ns(1000.0)
    assert 0 <= first_ns < 1e9
    assert clock.stamp_ns(1066.5) == first_ns + 66_500_000
    after_reset_ns = clock.stamp_ns(3.0)
    assert after_reset_ns > first_ns + 66_500_000
    assert clock.stamp_ns(4.0) == after_reset_ns + 1_000_000


def test_fly_with_a_realsense_recording_on_the_emulated_vehicle(rs, tmp_path):
    """`ppacap fly --drone mavlink --camera realsense --detector onnx`: the real backends end to end."""
    from test_cli import invoke
    from test_mavlink import free_port
    from test_yolo import _export, _people

    from ppacap import topics
    from ppacap.artifacts.container import ArtifactReader
    from ppacap.backends.mavlink.emulator import VehicleEmulator

    recording = tmp_path / "walk.db3"
    write_recording(rs, recording, 30)
    _export(tmp_path / "pose.onnx", _people())  # a fixed "person" in every image
    port = free_port()
    with VehicleEmulator(port, position_ned_m=(0.0, 0.0, -2.0)):
        result = invoke(
            "fly", "--drone", "mavlink", "--connect", f"udpin:127.0.0.1:{port}", "--camera", "realsense",
            "--realsense-bag", str(recording), "--detector", "onnx", "--detector-model", str(tmp_path / "pose.onnx"),
            "-o", str(tmp_path / "flight.mcap"),
        )  # fmt: skip
    assert result.exit_code == 0, result.output
    assert "actor in view" not in result.output and "frame to setpoint p50" in result.output
    per_topic: dict[str, list] = {}
    for raw in ArtifactReader(tmp_path / "flight.mcap"):
        per_topic.setdefault(raw.topic, []).append(raw.decode())
    played = len(per_topic[topics.COLOR])
    assert played >= 20 and len(per_topic[topics.DEPTH]) == played == len(per_topic[topics.LOOP_STEP])
    assert len(per_topic[topics.DETECTION]) == played and all(d.backend == "onnx" for d in per_topic[topics.DETECTION])
    assert {state.source.name for state in per_topic[topics.DRONE_STATE]} == {"MAVLINK"}
    assert per_topic[topics.CALIBRATION][0].K == [COLOR_K[0], 0.0, COLOR_K[2], 0.0, COLOR_K[1], COLOR_K[3], 0.0, 0.0, 1.0]
    assert topics.ACTOR_TRUTH not in per_topic and topics.ACTOR_OBSERVATION in per_topic
    # The recorded flight (no truth) reconstructs without error: windows, and a whole-body model or a warning why not.
    recon = invoke("reconstruct", str(tmp_path / "flight.mcap"), "-o", str(tmp_path / "recon.mcap"), "--body.fit.pose-iterations", "10",
                   "--body.fit.shape-iterations", "10")  # fmt: skip
    assert recon.exit_code == 0 and "Traceback" not in recon.output, recon.output
