"""`ppacap view`: inputs checked before any viewer starts, what the recording holds, and the served
web viewer of a short flight and its reconstruction looked at in a real headless browser."""

from __future__ import annotations

import base64
import json
import os
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from test_cli import assert_clean_error, run

from conftest import write_small
from ppacap.artifacts.container import ArtifactReader, RecordingWriter
from ppacap.messages.foxglove import CompressedImage, PointCloud
from ppacap.messages.images import decode_color, decode_mask
from ppacap.messages.ppacap import DroneState
from ppacap.viewer.view import free_port

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
SOFTWARE_GL = ("--use-angle=swiftshader", "--enable-unsafe-swiftshader")
"""Headless Chromium has no GPU: Rerun's viewer draws with WebGL on SwiftShader, Chromium's software renderer."""
WINDOW = (1280, 720)
CONTENT_TIMEOUT_S = 150.0
"""The first frame of the viewer takes seconds (its wasm compiles, the data decodes, all in software), longer on a busy machine."""
SCREENSHOT_ENV = "PPACAP_VIEW_SCREENSHOT"
"""Where the browser test also writes its screenshot (docs/view.png was made so)."""


@pytest.fixture(scope="module")
def flight_and_recon(tmp_path_factory, body):
    """A 2 s simulated flight with the live loop (detection, track, plan) at 424x240, and its reconstruction."""
    from ppacap.geometry.camera import CameraPreset
    from ppacap.live.config import FlightParams, SimCameraConfig
    from ppacap.live.flight import run_flight

    folder = tmp_path_factory.mktemp("view")
    flight, recon = folder / "flight.mcap", folder / "recon.mcap"
    run_flight(FlightParams(camera=SimCameraConfig(duration_s=2.0), camera_preset=CameraPreset.D435_424), flight)
    result = run("reconstruct", str(flight), "-o", str(recon))
    assert result.returncode == 0, result.stderr
    return flight, recon


def test_an_unreadable_file_is_one_error_before_any_viewer(tmp_path, flight_and_recon):
    bad = tmp_path / "notes.mcap"
    bad.write_text("not a recording")
    rrd = tmp_path / "view.rrd"
    result = run("view", str(flight_and_recon[0]), str(bad), "--save", str(rrd))
    assert_clean_error(result, "not an MCAP file")
    assert not rrd.exists()
    assert_clean_error(run("view", str(tmp_path / "missing.mcap"), "--web"), "no such file")


def test_a_file_with_no_known_topics_says_so(tmp_path):
    other = tmp_path / "other.mcap"
    with RecordingWriter(other) as writer:
        writer.write_raw("/lidar/scan", schema_name="acme.Scan", schema_data=b"{}", data=b"{}", log_time_ns=0)
    result = run("view", str(other), "--save", str(tmp_path / "view.rrd"))
    assert_clean_error(result, "no topic that ppacap view shows; it holds /lidar/scan (acme.Scan)")


@pytest.mark.skipif(sys.platform != "linux", reason="an X11 display that does not exist is a Linux notion")
def test_a_native_viewer_that_cannot_open_its_window_is_one_error(tmp_path):
    path = tmp_path / "small.mcap"
    write_small(path)
    env = {**os.environ, "DISPLAY": ":12345"}
    env.pop("WAYLAND_DISPLAY", None)
    result = subprocess.run(
        [sys.executable, "-m", "ppacap", "view", str(path)], check=False, env=env, capture_output=True, text=True, timeout=120
    )
    assert result.returncode == 2 and result.stderr.strip().splitlines()[-1].startswith("error: the Rerun viewer did not start"), (
        result.stderr
    )
    assert "Traceback" not in result.stderr


def test_web_and_save_are_one_or_the_other(tmp_path):
    path = tmp_path / "small.mcap"
    write_small(path)
    assert_clean_error(run("view", str(path), "--web", "--save", str(tmp_path / "v.rrd")), "--web and --save")


def _rrd_columns(rrd: Path) -> dict[str, dict[str, list]]:
    """Entity path -> column -> values, over every chunk of an .rrd file, in row order."""
    from rerun.chunk import RrdReader

    found: dict[str, dict[str, list]] = {}
    for chunk in RrdReader(rrd).stream():
        batch = chunk.to_record_batch()
        columns = found.setdefault(chunk.entity_path, {})
        for name in batch.schema.names:
            if ":" in name:  # components; the row ids and times are left out
                columns.setdefault(name, []).extend(batch.column(name).to_pylist())
    return found


def test_the_rrd_holds_every_panel_of_the_flight_and_its_reconstruction(tmp_path, flight_and_recon):
    """The saved recording has the camera's images, frustum and transforms, the scenes, the
    reconstruction's clouds with all their points, the drone's trail and the plots."""
    flight, recon = flight_and_recon
    rrd = tmp_path / "view.rrd"
    result = run("view", str(flight), str(recon), "--save", str(rrd))
    assert result.returncode == 0, result.stderr
    assert f"wrote {rrd}" in result.stdout and "warning" not in result.stderr
    found = _rrd_columns(rrd)
    for entity in (
        "/world/drone", "/world/drone/camera", "/world/drone/camera/color", "/world/drone/camera/depth",
        "/world/drone/camera/color/overlay", "/world/actor_mesh/actor/mesh", "/world/plan_scene/actor-cuboid/cubes",
        "/world/plan_scene/planned-view/arrows", "/world/recon/cloud", "/world/drone_trail", "/world/actor_track",
        "/plots/actor_x_y/track", "/plots/actor_x_y/truth", "/plots/loop_latency_ms", "/plots/recon_fitness",
        "/world/recon_body/body/mesh", "/world/recon_body_mesh/body-standing/models", "/world/recon_body_mesh/body-standing/models/asset",
    ):  # fmt: skip
        assert entity in found, f"{entity} missing from {sorted(found)}"
    assert "Pinhole:image_from_camera" in found["/world/drone/camera"]
    clouds = [m.decode_as(PointCloud) for m in ArtifactReader(recon).messages(["/recon/cloud"])]
    logged = sorted(len(points) for points in found["/world/recon/cloud"]["Points3D:positions"])
    assert logged == sorted(len(c.data) // c.point_stride for c in clouds)
    strip = found["/world/drone_trail"]["LineStrips3D:strips"][0][0]
    states = [m.decode_as(DroneState) for m in ArtifactReader(flight).messages(["/drone/state"])]
    assert len(strip) == len(states)
    assert np.allclose(strip[-1], [states[-1].pose.position.x, states[-1].pose.position.y, states[-1].pose.position.z], atol=1e-5)


def test_evaluation_scores_join_the_timeline_and_a_wrong_csv_is_refused(tmp_path, flight_and_recon):
    """`ppacap eval flight`'s directory (its flight_scores.csv) plots coverage and Chamfer distance per source at their times."""
    flight, recon = flight_and_recon
    scores = tmp_path / "eval-flight"
    rows = [
        {"source": source, "stamp_ns": i * 66_666_666, "points": 900, "coverage": 0.25 + 0.01 * i, "chamfer_mm": 9.0 - i,
         "chamfer_forward_mm": 8.0, "chamfer_backward_mm": 10.0}
        for i, source in enumerate(["frame", "frame", "window"])
    ]  # fmt: skip
    from ppacap.evaluation.scoring import write_csv

    write_csv(scores / "flight_scores.csv", rows)
    rrd = tmp_path / "view.rrd"
    result = run("view", str(flight), str(recon), str(scores), "--save", str(rrd))
    assert result.returncode == 0 and "and 3 scores" in result.stdout, result.stderr
    found = _rrd_columns(rrd)
    assert [v for v in found["/plots/eval/coverage_pct/frame"]["Scalars:scalars"] if v is not None] == [[25.0], [26.0]]
    assert [v for v in found["/plots/eval/chamfer_mm/window"]["Scalars:scalars"] if v is not None] == [[7.0]]
    other = tmp_path / "table.csv"
    other.write_text("a,b\n1,2\n")
    assert_clean_error(run("view", str(flight), str(other), "--save", str(rrd)), "not a flight_scores.csv of `ppacap eval flight`")


class WebDriverError(Exception):
    """A WebDriver error response: its error code (``timeout``, ``no such element``, ...) and message."""

    def __init__(self, error: str, message: str) -> None:
        super().__init__(f"{error}: {message}")
        self.error = error


class WebDriver:
    """The few WebDriver calls the test needs, spoken to chromedriver over HTTP on 127.0.0.1."""

    def __init__(self, port: int) -> None:
        self.base = f"http://127.0.0.1:{port}"
        self.session = ""

    def call(self, method: str, path: str, body: dict | None = None) -> dict:
        data = None if body is None else json.dumps(body).encode()
        request = urllib.request.Request(self.base + path, data=data, method=method, headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(request, timeout=CONTENT_TIMEOUT_S) as response:
                return json.loads(response.read())
        except urllib.error.HTTPError as error:
            value = json.loads(error.read() or b"{}").get("value", {})
            raise WebDriverError(value.get("error", str(error.code)), value.get("message", str(error))) from None

    def start(self, *arguments: str) -> None:
        options = {"binary": CHROMIUM, "args": ["--headless=new", "--no-sandbox", f"--window-size={WINDOW[0]},{WINDOW[1]}", *arguments]}
        capabilities = {"capabilities": {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": options}}}
        self.session = self.call("POST", "/session", capabilities)["value"]["sessionId"]

    def open(self, url: str) -> None:
        self.call("POST", f"/session/{self.session}/url", {"url": url})

    def screenshot(self, *, deadline: float) -> np.ndarray:
        """The page as RGB; asked again while chromedriver answers that the renderer is busy (its
        "timeout" error, under a loaded machine's software GL) and the monotonic deadline allows."""
        import cv2

        while True:
            try:
                png = base64.b64decode(self.call("GET", f"/session/{self.session}/screenshot")["value"])
                break
            except WebDriverError as error:
                if error.error != "timeout" or time.monotonic() > deadline:
                    raise
                time.sleep(1.0)
        return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def quit(self) -> None:
        if self.session:
            self.call("DELETE", f"/session/{self.session}")


QUANTUM = 16
"""Colours are compared in bins of 16 levels per channel."""


def _bins(pixels: np.ndarray) -> np.ndarray:
    return (pixels.reshape(-1, 3).astype(np.int64) // QUANTUM) @ np.array([256, 16, 1])


def _centres(bins: np.ndarray) -> np.ndarray:
    return (np.stack([bins // 256, bins // 16 % 16, bins % 16], axis=1) + 0.5) * QUANTUM


def _near(pixels: np.ndarray, colours: np.ndarray, tolerance: float) -> np.ndarray:
    distance = np.linalg.norm(pixels.reshape(-1, 1, 3).astype(float) - colours.reshape(1, -1, 3), axis=2)
    return distance.min(axis=1) < tolerance


def recorded_colours(flight: Path) -> tuple[np.ndarray, np.ndarray]:
    """The last frame's palette (bins holding 0.1 % of its pixels) and the actor's own colours:
    mean colours of the bins that hold 2 % of the actor's pixels (by the simulation's mask) and
    almost none of the rest of the frame."""
    reader = ArtifactReader(flight)
    image = decode_color([m.decode_as(CompressedImage) for m in reader.messages(["/camera/color"])][-1])
    mask = decode_mask([m.decode_as(CompressedImage) for m in reader.messages(["/camera/mask"])][-1])
    frame = np.bincount(_bins(image), minlength=4096)
    palette = _centres(np.flatnonzero(frame > 0.001 * mask.size))
    on, off = np.bincount(_bins(image[mask]), minlength=4096) / mask.sum(), np.bincount(_bins(image[~mask]), minlength=4096) / (~mask).sum()
    actor_bins = np.flatnonzero((on > 0.02) & (off < 0.002))
    actor = np.array([image[mask][_bins(image[mask]) == b].mean(axis=0) for b in actor_bins])
    return palette, actor


def panel_content(shot: np.ndarray, palette: np.ndarray, actor: np.ndarray) -> dict[str, float]:
    """What the colour panel (left column, top) and the 3D panel (middle column) show, by the
    blueprint's column shares 1 : 2 : 1.2, inside margins that leave out titles and borders."""
    height, width, _ = shot.shape
    colour = shot[int(0.17 * height) : int(0.42 * height), int(0.02 * width) : int(0.22 * width)]
    scene = shot[int(0.12 * height) : int(0.88 * height), int(0.26 * width) : int(0.69 * width)]
    background = _centres(np.bincount(_bins(scene)).argmax()[None])
    return {
        "colour panel in the frame's palette": float(_near(colour, palette, 24).mean()),
        "colour panel actor pixels": float(_near(colour, actor, 20).sum()),
        "3D panel off its background": float((~_near(scene, background, 40)).mean()),
        "3D panel actor pixels": float(_near(scene, actor, 20).sum()),
    }


def content_shown(found: dict[str, float]) -> bool:
    return (
        found["colour panel in the frame's palette"] > 0.8 and found["colour panel actor pixels"] >= 100
        and found["3D panel off its background"] > 0.02 and found["3D panel actor pixels"] >= 100
    )  # fmt: skip


@pytest.mark.skipif(CHROMIUM is None, reason="no chromium: install it with `apt-get install -y chromium chromium-driver` (Debian 12)")
def test_the_web_viewer_shows_the_image_and_the_3d_scene_in_a_real_browser(tmp_path, flight_and_recon):
    """`ppacap view --web` serves on 127.0.0.1; headless Chromium opens the address it prints and,
    once drawn, the colour panel shows the recorded frame (its palette, the actor's colours) and
    the 3D panel shows a scene with the actor in it (mesh preview and reconstruction)."""
    assert CHROMEDRIVER is not None, "chromium is installed but chromedriver is not: apt-get install -y chromium-driver"
    flight, recon = flight_and_recon
    palette, actor = recorded_colours(flight)
    assert len(actor) >= 2
    viewer = subprocess.Popen(
        [sys.executable, "-m", "ppacap", "view", str(flight), str(recon), "--web"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    driver_port = free_port()
    driver = subprocess.Popen(
        [CHROMEDRIVER, f"--port={driver_port}", "--allowed-ips=127.0.0.1"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    browser = WebDriver(driver_port)
    try:
        assert viewer.stdout is not None
        line = viewer.stdout.readline()
        assert line.startswith("serving ") and " at http://127.0.0.1:" in line, (line, viewer.stderr.read() if viewer.poll() else "")
        address = line.split(" at ", 1)[1].split()[0]
        browser.start(*SOFTWARE_GL)
        browser.open(address)
        deadline = time.monotonic() + CONTENT_TIMEOUT_S
        shot = browser.screenshot(deadline=deadline)
        found = panel_content(shot, palette, actor)
        while not content_shown(found) and time.monotonic() < deadline:
            time.sleep(1.0)
            shot = browser.screenshot(deadline=deadline)
            found = panel_content(shot, palette, actor)
        import cv2

        for path in [tmp_path / "view.png", *([Path(os.environ[SCREENSHOT_ENV])] if os.environ.get(SCREENSHOT_ENV) else [])]:
            cv2.imwrite(str(path), cv2.cvtColor(shot, cv2.COLOR_RGB2BGR))
        assert content_shown(found), found
    finally:
        browser.quit()
        driver.terminate()
        viewer.terminate()
        driver.wait(timeout=30)
        viewer.wait(timeout=30)
