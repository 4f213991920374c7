"""Pooling fitted poses by gait phase: the phase is found from noisy poses, pooling brings them
closer to the walk, and a person who is not walking keeps each frame's own pose."""

import numpy as np
import pytest

from ppacap.bodyfit.gait_phase import GaitSeries, estimate_phase, pool_by_phase, swing_rad
from ppacap.sim.gait import gait_pose, standing_pose

FRAME_S = 0.2  # every third frame at 15 Hz, as the fit's default frame_step


def _walk(
    cadence_hz: np.ndarray, *, noise_rad: float, seed: int, frame_s: float = FRAME_S
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Times (N,), true phases (N,), true and noisy poses (N, J, 3) of a walk whose cadence (N,) may change."""
    times = np.arange(len(cadence_hz)) * frame_s
    phase = np.concatenate([[0.13], 0.13 + np.cumsum(cadence_hz[1:] * frame_s)])
    truth = np.stack([gait_pose(p, stride_m=1.4 * c / 0.8, leg_m=0.9, stepping=False).rotvecs for p, c in zip(phase, cadence_hz)])
    noisy = truth + np.random.default_rng(seed).normal(0.0, noise_rad, truth.shape)
    return times, phase, truth, noisy


def _circular_spread(cycles: np.ndarray) -> float:
    """Spread (cycles) of a set of phase differences about their circular mean."""
    z = np.exp(2j * np.pi * cycles)
    return float(np.abs(np.angle(z / np.mean(z))).max() / (2 * np.pi))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_gait_phase_is_found_from_noisy_poses_through_a_change_of_pace(seed):
    cadence = np.concatenate([np.full(75, 0.8), np.full(75, 1.1)])
    times, phase, _, noisy = _walk(cadence, noise_rad=0.1, seed=seed)
    gait = estimate_phase(times, swing_rad(noisy), half_window_s=4.0)
    away = np.abs(times - times[75]) > 4.0  # a window that straddles the change sees both paces
    assert _circular_spread(gait.phase[away] - phase[away]) < 0.05
    assert np.allclose(gait.cadence_hz[away], cadence[away], atol=0.03)
    assert gait.periodic[away].min() > 0.9


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_pooling_brings_noisy_poses_closer_to_the_walk(seed):
    times, _, truth, noisy = _walk(np.full(450, 0.8), noise_rad=0.15, seed=seed, frame_s=FRAME_S / 3)
    fitted = slice(None, None, 3)  # the series from every third frame's pose, as the fit's frame_step
    series = GaitSeries.fit(times[fitted], noisy[fitted], half_window_s=4.0, harmonics=3)
    pooled = pool_by_phase(series, times, noisy, share=1.0)
    before = np.abs(noisy - truth).mean()
    assert np.abs(pooled[fitted] - truth[fitted]).mean() < 0.6 * before
    between = np.arange(len(times)) % 3 != 0  # the poses between fitted ones follow the gait too
    assert np.abs(pooled[between] - truth[between]).mean() < 0.6 * before
    half = pool_by_phase(series, times, noisy, share=0.5)
    np.testing.assert_allclose(half, 0.5 * (noisy + pooled), atol=1e-12)


def test_a_person_standing_still_keeps_each_frames_own_pose():
    standing = np.repeat(standing_pose().rotvecs[None], 40, axis=0)
    times, _, _, walking = _walk(np.full(60, 0.8), noise_rad=0.05, seed=3)
    noisy = np.concatenate([walking, standing + np.random.default_rng(4).normal(0.0, 0.02, standing.shape)])
    times = np.arange(len(noisy)) * FRAME_S
    series = GaitSeries.fit(times, noisy, half_window_s=4.0, harmonics=3)
    pooled, gait = pool_by_phase(series, times, noisy, share=0.7), series.gait
    still = times > times[60] + 4.0
    assert gait.periodic[still].max() == 0.0
    np.testing.assert_array_equal(pooled[still], noisy[still])
    assert gait.periodic[: 60 - 25].min() > 0.9


def test_no_pooling_and_too_few_frames_leave_the_poses_as_fitted():
    times, _, _, noisy = _walk(np.full(30, 0.8), noise_rad=0.1, seed=5)
    series = GaitSeries.fit(times, noisy, half_window_s=4.0, harmonics=3)
    np.testing.assert_array_equal(pool_by_phase(series, times, noisy, share=0.0), noisy)
    few = GaitSeries.fit(times[:5], noisy[:5], half_window_s=4.0, harmonics=3)
    np.testing.assert_array_equal(pool_by_phase(few, times[:5], noisy[:5], share=0.7), noisy[:5])
    assert np.isfinite(estimate_phase(times[:1], swing_rad(noisy[:1]), half_window_s=4.0).phase).all()
