"""The mixed-pixel filter: readings between two surfaces and background seen through the mask's
margin are dropped, no average reaches across a depth step, and a smooth surface keeps its pixels."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import windows_only
from ppacap import topics
from ppacap.artifacts.container import ArtifactReader
from ppacap.geometry.camera import CameraPreset, StereoDepthNoise
from ppacap.geometry.metrics import surface_samples
from ppacap.messages.ppacap import ActorTruth, ReconWindow
from ppacap.pipeline.cache import CacheStore
from ppacap.pipeline.frames import FrameGrouper
from ppacap.pipeline.runner import run_stage
from ppacap.pipeline.stage import Envelope
from ppacap.reconstruction.fusion import ReconstructParams, same_surface_depth, smooth_masked_depth
from ppacap.stages.reconstruct import RECONSTRUCT, ReconstructProcessor

NOISE = StereoDepthNoise()
FOCAL_PX = CameraPreset.D435.spec().focal_px
"""The d435 preset's focal length at 640x480 (462 px)."""


def _filter(depth_m: np.ndarray, mask: np.ndarray, size_px: int = 5) -> tuple[np.ndarray, np.ndarray]:
    return same_surface_depth(depth_m, mask, size_px=size_px, sigmas=3.0, noise=NOISE, focal_px=FOCAL_PX)


def _noisy(true_m: np.ndarray, rng: np.random.Generator, *, correlation_px: float = 0.0) -> np.ndarray:
    """True depth plus the D435 model's noise, independent per pixel or correlated over
    ``correlation_px`` (a Gaussian blur of white noise rescaled to unit RMS: same per-pixel RMS)."""
    white = rng.standard_normal(true_m.shape).astype(np.float32)
    if correlation_px > 0:
        white = cv2.GaussianBlur(white, (0, 0), correlation_px)
        white /= white.std()
    return (true_m + white * NOISE.sigma_m(true_m, FOCAL_PX)).astype(np.float32)


@pytest.mark.parametrize("seed", range(4))
def test_mixed_pixels_at_a_depth_step_are_dropped_and_no_average_crosses_it(seed):
    """A limb 50-80 cm in front of the body at 3 m, with a column of flying pixels between the two
    along the step: every flying pixel goes, and every kept depth is its own surface's."""
    rng = np.random.default_rng(seed)
    near_m, step_m, edge = 3.0, rng.uniform(0.5, 0.8), int(rng.integers(30, 50))
    true = np.full((60, 80), near_m + step_m, dtype=np.float32)
    true[:, :edge] = near_m
    depth = _noisy(true, rng)
    mixed = np.zeros(true.shape, dtype=bool)
    mixed[:, edge] = True
    depth[mixed] = near_m + rng.uniform(0.35, 0.65, size=mixed.sum()) * step_m
    mask = np.ones(true.shape, dtype=bool)

    filtered, dropped = _filter(depth, mask)
    assert dropped[mixed].all()
    assert dropped[~mixed].mean() < 0.02, "a noise tail, not the surfaces"
    kept = ~dropped
    assert np.abs(filtered[kept] - true[kept]).max() < 0.1, "no point in the gap"
    ideal = np.where(
        true == near_m, smooth_masked_depth(depth, ~mixed & (true == near_m), 5), smooth_masked_depth(depth, ~mixed & (true > near_m), 5)
    )

    def rms(estimate: np.ndarray) -> float:
        return float(np.sqrt(np.mean((estimate[kept] - true[kept]) ** 2)))

    assert rms(filtered) < 1.3 * rms(ideal), "as good as averaging each surface on its own"
    plain = smooth_masked_depth(depth, mask, 5)
    assert np.abs(plain[kept] - true[kept]).max() > 0.15, "the plain average reaches across the step"


@pytest.mark.parametrize(("seed", "correlation_px"), [(0, 0.0), (1, 0.0), (2, 1.5), (3, 3.0)])
def test_a_smooth_slanted_surface_keeps_its_pixels_with_independent_or_correlated_noise(seed, correlation_px):
    """A plane at 2.5 to 4.5 m sloping 1 cm per pixel (about 55 degrees at 3 m): hardly a pixel goes."""
    rng = np.random.default_rng(seed)
    rows, cols = np.mgrid[0:120, 0:90]
    true = (2.5 + 0.01 * cols + 0.008 * rows).astype(np.float32)
    mask = np.ones(true.shape, dtype=bool)
    mask[:10, :10] = False  # an irregular outline
    depth = _noisy(true, rng, correlation_px=correlation_px)
    filtered, dropped = _filter(depth, mask)
    assert not dropped[~mask].any() and not filtered[~mask].any()
    assert dropped[mask].mean() < 0.01
    kept = mask & ~dropped
    plain = smooth_masked_depth(depth, mask, 5)
    assert np.abs(filtered[kept] - plain[kept]).mean() < 0.003, "on one surface it averages as the plain filter does"


def test_background_seen_through_the_masks_margin_is_dropped():
    """A mask one pixel wider than the actor (on each side): the ground 3 m behind it, seen through that margin, goes."""
    rng = np.random.default_rng(5)
    actor = np.zeros((80, 60), dtype=bool)
    actor[10:70, 20:40] = True
    margin = cv2.dilate(actor.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))).astype(bool) & ~actor
    true = np.where(actor, np.float32(4.0), np.float32(7.0))
    filtered, dropped = _filter(_noisy(true, rng), actor | margin)
    assert dropped[margin].all()
    assert dropped[actor].mean() < 0.02
    assert np.abs(filtered[actor & ~dropped] - 4.0).max() < 0.1


def test_raw_depth_drops_the_flying_pixels_too():
    """With the depth filter at 1 (raw depth) the median of 3 x 3 pixels still tells a flying pixel."""
    rng = np.random.default_rng(6)
    true = np.full((40, 40), 3.5, dtype=np.float32)
    true[:, :20] = 3.0
    depth = _noisy(true, rng)
    depth[:, 20] = 3.25
    filtered, dropped = _filter(depth, np.ones(true.shape, dtype=bool), size_px=1)
    assert dropped[:, 20].all() and dropped[:, [0, 10, 30, 39]].mean() < 0.02
    np.testing.assert_array_equal(filtered[~dropped], depth[~dropped])


@pytest.fixture(scope="module")
def d435_flight(tmp_path_factory, body):
    """A 3 s flight of `ppacap fly --scenario circle` (d435 at 640x480): limbs occlude each other over a few pixels."""
    from ppacap.live.config import FlightParams, SimCameraConfig
    from ppacap.live.flight import run_flight

    params = FlightParams(camera=SimCameraConfig(duration_s=3.0, scenario="circle"), camera_preset=CameraPreset.D435)
    path = tmp_path_factory.mktemp("d435") / "flight.mcap"
    run_flight(params, path)
    return path


def test_the_reconstruct_stage_puts_fewer_points_off_the_actor_and_counts_what_it_dropped(d435_flight, tmp_path):
    """Each frame's actor points by the recorded (exact) pose, against the true surface: the plain
    average puts points between limbs and body (more than 3 sigma of the frame's filtered depth
    noise off it; 87 here), the filter under a third as many (20), and it loses few points."""
    from ppacap.sim.actor import regenerate_many

    grouper, frames = FrameGrouper(), []
    for raw in ArtifactReader(d435_flight).messages([*RECONSTRUCT.input_topics, topics.ACTOR_TRUTH]):
        done = grouper.add(Envelope.from_raw(raw))
        if done is not None:
            frames.append(done)
    truths = regenerate_many([frame.get(topics.ACTOR_TRUTH, ActorTruth) for frame in frames])
    surfaces = [cKDTree(surface_samples(t.vertices_m, t.triangles, 50000, seed=0)) for t in truths]
    stray, points, dropped = {}, {}, 0
    for sigmas in (0.0, 3.0):
        processor = ReconstructProcessor(ReconstructParams(mixed_pixel_sigmas=sigmas, ground="none"))
        stray[sigmas] = points[sigmas] = 0
        for frame, surface in zip(frames, surfaces, strict=True):
            cloud = processor._cloud(frame)
            distance_m = surface.query(cloud.points_m)[0]
            stray[sigmas] += int((distance_m > 3 * cloud.noise_m).sum())  # beyond what the depth noise explains
            points[sigmas] += len(distance_m)
            dropped += cloud.mixed_pixels
    assert stray[0.0] > 40, "the plain average leaves points off the actor"
    assert stray[3.0] < stray[0.0] / 3, stray
    assert points[3.0] > 0.98 * points[0.0]
    assert dropped == points[0.0] - points[3.0]

    out = tmp_path / "recon.mcap"
    run_stage(RECONSTRUCT, windows_only(), [d435_flight], out, cache=CacheStore(tmp_path / "c"))
    windows = [raw.decode_as(ReconWindow) for raw in ArtifactReader(out).messages([topics.RECON_WINDOW])]
    assert windows and sum(w.mixed_pixels for w in windows) > 0 and all(w.mixed_pixels < 0.05 * w.actor_pixels for w in windows)
