"""Ray-cast rendering against geometry: exact depths and pinhole pixel counts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ppacap.geometry.camera import CameraPreset, CameraSpec, StereoDepthNoise
from ppacap.geometry.transforms import look_at_rotation, make_transform
from ppacap.sim.render import NoiseSampler, render

SPEC = CameraPreset.D435.spec()


def camera_at(eye, target) -> np.ndarray:
    return make_transform(look_at_rotation(eye, target), eye)


def test_depth_pixel_equals_ray_triangle_distance():
    rng = np.random.default_rng(7)
    world_from_camera = camera_at([0.0, -6.0, 10.0], [0.0, 0.0, 10.0])
    triangle = np.array([[-1.5, 0.0, 9.0], [1.5, 0.5, 9.2], [0.2, -0.4, 11.5]]) + rng.normal(0, 0.1, (3, 3))
    out = render(SPEC, world_from_camera, triangle, np.array([[0, 1, 2]]), np.full((3, 3), 200, np.uint8))
    rows, cols = np.nonzero(out.mask)
    assert len(rows) > 1000
    normal = np.cross(triangle[1] - triangle[0], triangle[2] - triangle[0])
    k = SPEC.intrinsics
    rays_camera = np.stack([(cols + 0.5 - k[0, 2]) / k[0, 0], (rows + 0.5 - k[1, 2]) / k[1, 1], np.ones_like(rows, float)], -1)
    rays_world = rays_camera @ world_from_camera[:3, :3].T
    eye = world_from_camera[:3, 3]
    t = ((triangle[0] - eye) @ normal) / (rays_world @ normal)  # ray parameter with camera z = 1 per unit t
    np.testing.assert_allclose(out.depth_m[rows, cols], t, rtol=2e-5)
    assert np.all(out.triangle_id[out.mask] == 0) and np.all(out.triangle_id[~out.mask] == -1)


@pytest.mark.parametrize(("distance_m", "incidence_deg"), [(4.0, 0.0), (5.0, 30.0), (6.0, 45.0), (8.0, 60.0)])
def test_unit_square_covers_the_pinhole_pixel_count(distance_m, incidence_deg):
    """A 1 m^2 square at distance d and incidence b covers f^2 cos(b) / d^2 pixels, within 2%."""
    b = math.radians(incidence_deg)
    centre = np.array([0.0, 0.0, 20.0])
    u = np.array([math.cos(b), math.sin(b), 0.0])  # in-plane axes of a square turned by b about z
    w = np.array([0.0, 0.0, 1.0])
    corners = np.array([centre + sx * 0.5 * u + sy * 0.5 * w for sx, sy in ((-1, -1), (1, -1), (1, 1), (-1, 1))])
    world_from_camera = camera_at(centre - [0.0, distance_m, 0.0], centre)
    out = render(SPEC, world_from_camera, corners, np.array([[0, 1, 2], [0, 2, 3]]), np.full((4, 3), 200, np.uint8))
    expected = SPEC.focal_px**2 * math.cos(b) / distance_m**2
    assert out.mask.sum() == pytest.approx(expected, rel=0.02)


def test_d435_preset_geometry():
    assert SPEC.width_px == 640 and SPEC.height_px == 480 and SPEC.rate_hz == 15.0
    assert math.degrees(SPEC.hfov_rad) == pytest.approx(69.4)
    assert SPEC.focal_px == pytest.approx(320 / math.tan(math.radians(34.7)))
    paper = CameraPreset.PAPER.spec()
    assert (paper.width_px, paper.height_px, paper.noise) == (1920, 1080, None)
    assert paper.focal_px == pytest.approx(960.0)


def test_stereo_noise_grows_with_the_square_of_range():
    noise = StereoDepthNoise(dropout=0.0)
    rng = np.random.default_rng(0)
    sigmas = []
    for depth in (1.0, 2.0, 4.0):
        samples = noise.sample(np.full((200, 300), depth), SPEC.focal_px, rng)
        sigmas.append(samples.std())
    assert sigmas[1] / sigmas[0] == pytest.approx(4.0, rel=0.05)
    assert sigmas[2] / sigmas[1] == pytest.approx(4.0, rel=0.05)
    assert sigmas[0] == pytest.approx(0.08 / (SPEC.focal_px * 0.05), rel=0.05)


def test_stereo_noise_is_correlated_like_a_matching_window_and_steps_in_disparity():
    """Neighbours' errors correlate as the Gaussian kernel says (exp(-1/(4 s^2)) one pixel apart),
    far pixels' do not, and every reading is f b over a whole number of 1/32 px disparity steps."""
    noise = StereoDepthNoise(dropout=0.0)
    depth = noise.sample(np.full((300, 400), 3.0), SPEC.focal_px, np.random.default_rng(2))
    error = depth - depth.mean()

    def correlation(a, b):
        return float(np.corrcoef(a.ravel(), b.ravel())[0, 1])

    assert correlation(error[:, :-1], error[:, 1:]) == pytest.approx(math.exp(-1 / (4 * noise.correlation_px**2)), abs=0.02)
    assert correlation(error[:-1], error[1:]) == pytest.approx(math.exp(-1 / (4 * noise.correlation_px**2)), abs=0.02)
    assert abs(correlation(error[:, :-20], error[:, 20:])) < 0.05
    steps = SPEC.focal_px * noise.baseline_m / depth / noise.disparity_step_px
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-3)


@pytest.mark.parametrize("size_px", [1, 3, 5])
def test_averaging_correlated_noise_leaves_what_the_model_says(size_px):
    """The reconstruction's per-frame noise after its size x size depth mean: the model's factor
    matches the RMS that the mean of sampled noise leaves (1 / size only for independent pixels)."""
    import cv2

    noise = StereoDepthNoise(dropout=0.0, disparity_step_px=0.0)
    depth = noise.sample(np.full((400, 400), 3.0), SPEC.focal_px, np.random.default_rng(size_px))
    averaged = cv2.blur(depth - 3.0, (size_px, size_px))[10:-10, 10:-10]
    sigma = float(noise.sigma_m(np.float32(3.0), SPEC.focal_px))
    assert averaged.std() / sigma == pytest.approx(noise.box_average_factor(size_px), rel=0.05)
    assert StereoDepthNoise(correlation_px=0.0).box_average_factor(size_px) == pytest.approx(1 / size_px)


def test_stereo_noise_drops_out_of_range_and_blobs_of_pixels():
    noise = StereoDepthNoise(dropout=0.1)
    depth = np.full((200, 300), 3.0)
    depth[:, :10], depth[:, -10:] = 0.1, 12.0
    noisy = noise.sample(depth, SPEC.focal_px, np.random.default_rng(1))
    assert np.all(noisy[:, :10] == 0) and np.all(noisy[:, -10:] == 0)
    holes = noisy[:, 10:-10] == 0
    assert holes.mean() == pytest.approx(0.1, abs=0.02)
    assert (holes[:, :-1] & holes[:, 1:]).sum() / holes[:, :-1].sum() > 0.5, "a hole's neighbour is mostly a hole too: blobs"


def test_pooled_noise_has_the_per_pixel_distribution_of_fresh_noise():
    noise = StereoDepthNoise(dropout=0.05)
    sampler = NoiseSampler(noise, (120, 160), seed=3)
    depth = np.full((120, 160), 3.0, dtype=np.float32)
    frames = np.stack([sampler.apply(depth, SPEC.focal_px) for _ in range(40)])
    kept = frames[frames > 0] - 3.0
    assert (frames == 0).mean() == pytest.approx(0.05, abs=0.015)
    assert kept.std() == pytest.approx(float(noise.sigma_m(np.float32(3.0), SPEC.focal_px)), rel=0.05)
    assert abs(kept.mean()) < 0.002
    assert not np.array_equal(frames[0], frames[1])


def test_rendering_is_aligned_and_shows_sky_and_ground():
    spec = CameraSpec(64, 48, math.radians(90), 15.0)
    out = render(spec, camera_at([0.0, 0.0, 2.0], [5.0, 0.0, 2.0]), np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros((0, 3), np.uint8))
    assert out.color.shape == (48, 64, 3) and out.depth_m.shape == (48, 64)
    assert np.all(out.depth_m[:24] == 0), "upper half: sky"
    assert np.all(out.depth_m[24:] > 0), "lower half: ground"
    assert not out.mask.any()
