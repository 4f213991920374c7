"""Pool a walk's fitted poses by gait phase: a walk repeats every step, so each frame's pose can
borrow the evidence of the frames at the same phase of other steps.

Per frame, the noise of d435 depth at 4 m places a limb no better than about 3 cm; the fitted
frames of a 30 s walk hold some 20 cycles of the same gait. The phase comes from the fit itself
(the left hip's flexion minus the right's swings once per gait cycle); each frame's rotation
vectors then move part of the way towards a low-order Fourier series in that phase, fitted to the
fitted frames near it in time. Where the swing is not periodic (standing, turning on the spot) the frame
keeps its own pose.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ppacap.sim.gait import DRIVEN_BONES

HIP_FLEXION = (DRIVEN_BONES.index("upperleg01.L"), DRIVEN_BONES.index("upperleg01.R"))
"""The bones whose x rotation (flexion, anny's local axes) gives the swing."""
CADENCE_HZ = (0.5, 1.5)
"""Gait cycles a second searched for: from a slow stroll to a brisk walk (two steps a cycle)."""
CADENCE_STEPS = 201
"""Frequencies tried in that range."""
PERIODIC_R2 = (0.3, 0.7)
"""A window's periodicity: the share of the swing's variance its best sinusoid explains; pooling
ramps from none at the first value to full at the second."""
MIN_SWING_RAD = (0.05, 0.15)
"""The sinusoid's amplitude (left minus right flexion) at which pooling starts and is full: a
person standing still shifts weight with a few hundredths of a radian, a walk swings about 0.5."""


@dataclass(frozen=True)
class GaitPhase:
    """Per fitted frame: where it is in its gait cycle and how periodic its neighbourhood is."""

    phase: np.ndarray
    """(N,) gait phase in cycles (its fractional part counts)."""
    cadence_hz: np.ndarray
    """(N,) the local best cycle frequency."""
    periodic: np.ndarray
    """(N,) in [0, 1]: 1 where the swing around the frame is a clear, wide sinusoid, 0 where not."""


def swing_rad(rotvecs: np.ndarray) -> np.ndarray:
    """(N,) left minus right hip flexion of poses (N, J, 3) of DRIVEN_BONES."""
    left, right = HIP_FLEXION
    return rotvecs[:, left, 0] - rotvecs[:, right, 0]


def estimate_phase(times_s: np.ndarray, swing: np.ndarray, *, half_window_s: float) -> GaitPhase:
    """Local gait phase of each sample of a swing signal (N,) at increasing times (N,): per sample,
    the best sinusoid (cadence in CADENCE_HZ, tricube weights over ``half_window_s`` either side)."""
    frequencies = np.linspace(*CADENCE_HZ, CADENCE_STEPS)
    dt = times_s[None, :] - times_s[:, None]  # (N, N): row i, each sample's time after sample i's
    w = tricube(dt, half_window_s)
    w /= w.sum(1, keepdims=True)
    mean = w @ swing
    centred = swing[None, :] - mean[:, None]  # (N, N)
    total = np.maximum((w * centred**2).sum(1), 1e-12)
    best_explained = np.full(len(times_s), -np.inf)
    best_a, best_b, cadence = np.zeros(len(times_s)), np.zeros(len(times_s)), np.zeros(len(times_s))
    for frequency in frequencies:  # per row, the weighted least-squares cos/sin amplitudes of the centred swing
        angle = 2 * np.pi * frequency * dt
        c, s = np.cos(angle), np.sin(angle)
        c -= (w * c).sum(1, keepdims=True)
        s -= (w * s).sum(1, keepdims=True)
        cc, ss, cs = (w * c * c).sum(1), (w * s * s).sum(1), (w * c * s).sum(1)
        cy, sy = (w * c * centred).sum(1), (w * s * centred).sum(1)
        determinant = np.maximum(cc * ss - cs**2, 1e-12)
        a = (ss * cy - cs * sy) / determinant
        b = (cc * sy - cs * cy) / determinant
        explained = a * cy + b * sy
        better = explained > best_explained
        best_explained[better], best_a[better], best_b[better], cadence[better] = explained[better], a[better], b[better], frequency
    a, b = best_a, best_b
    explained = best_explained
    r2 = np.clip(explained / total, 0.0, 1.0)
    amplitude = np.hypot(a, b)
    periodic = _ramp(r2, PERIODIC_R2) * _ramp(amplitude, MIN_SWING_RAD)
    # At dt = 0 the sinusoid is a cos(0) + b sin(0) about the window's mean: its phase is -atan2(b, a).
    phase = -np.arctan2(b, a) / (2 * np.pi)
    return GaitPhase(phase=phase, cadence_hz=cadence, periodic=periodic)


@dataclass(frozen=True)
class GaitSeries:
    """Fitted poses as a Fourier series in gait phase, local in time: at any time, the series fitted
    to the periodic poses within ``half_window_s`` (tricube weights), at that time's phase."""

    times_s: np.ndarray
    """(N,) the fitted poses' times, increasing."""
    rotvecs: np.ndarray
    """(N, J, 3) the fitted poses."""
    gait: GaitPhase
    unwrapped: np.ndarray
    """(N,) the phase, continuous in time (cycles)."""
    half_window_s: float
    harmonics: int

    @classmethod
    def fit(cls, times_s: np.ndarray, rotvecs: np.ndarray, *, half_window_s: float, harmonics: int) -> GaitSeries:
        """The series of poses (N, J, 3) at increasing times (N,); their phase from their hips' swing."""
        gait = estimate_phase(times_s, swing_rad(rotvecs), half_window_s=half_window_s)
        unwrapped = gait.phase.copy()
        for i in range(1, len(times_s)):  # each phase the nearest to the last one advanced at the local cadence
            expected = unwrapped[i - 1] + 0.5 * (gait.cadence_hz[i - 1] + gait.cadence_hz[i]) * (times_s[i] - times_s[i - 1])
            unwrapped[i] = expected + (gait.phase[i] - expected + 0.5) % 1.0 - 0.5
        return cls(times_s, rotvecs, gait, unwrapped, half_window_s, harmonics)

    def at(self, times_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The series' poses (M, J, 3) and the periodicity (M,) at times (M,) within the fitted span
        (both interpolated in time between the fitted poses; periodicity 0 where too few poses)."""
        count = len(self.times_s)
        periodic = np.interp(times_s, self.times_s, self.gait.periodic)
        if count < 2 * self.harmonics + 2:
            return np.repeat(self.rotvecs[:1], len(times_s), axis=0), np.zeros(len(times_s))
        basis = _basis(self.unwrapped, self.harmonics)  # (N, 2H+1)
        dt = self.times_s[None, :] - times_s[:, None]  # (M, N)
        w = tricube(dt, self.half_window_s) * self.gait.periodic[None, :]
        normal = np.einsum("ij,jk,jl->ikl", w, basis, basis)  # (M, 2H+1, 2H+1)
        right = np.einsum("ij,jk,jl->ikl", w, basis, self.rotvecs.reshape(count, -1))  # (M, 2H+1, 3J)
        ridge = 1e-6 * np.maximum(w.sum(1), 1e-12)[:, None, None] * np.eye(basis.shape[1])
        coefficients = np.linalg.solve(normal + ridge, right)
        series = np.einsum("ik,ikl->il", _basis(np.interp(times_s, self.times_s, self.unwrapped), self.harmonics), coefficients)
        return series.reshape(len(times_s), *self.rotvecs.shape[1:]), periodic


def pool_by_phase(series: GaitSeries, times_s: np.ndarray, rotvecs: np.ndarray, *, share: float) -> np.ndarray:
    """Poses (M, J, 3) at times (M,) each moved ``share`` of the way, times the walk's periodicity
    there, towards the gait series' pose at that time (a linear blend of rotation vectors: the two
    are a few degrees apart)."""
    if share <= 0:
        return rotvecs.copy()
    pooled, periodic = series.at(times_s)
    keep = (share * periodic)[:, None, None]
    return (1 - keep) * rotvecs + keep * pooled


def _basis(phase: np.ndarray, harmonics: int) -> np.ndarray:
    """(N, 2H+1): 1, then cos and sin of each harmonic of phases (N,) in cycles."""
    angle = 2 * np.pi * phase[:, None] * np.arange(1, harmonics + 1)
    return np.column_stack([np.ones(len(phase)), np.cos(angle), np.sin(angle)])


def tricube(dt_s: np.ndarray, half_window_s: float) -> np.ndarray:
    """Tricube weights of time offsets (any shape): 1 at 0, falling smoothly to 0 at +-half_window_s."""
    return np.clip(1.0 - np.abs(dt_s / half_window_s) ** 3, 0.0, None) ** 3


def _ramp(values: np.ndarray, edges: tuple[float, float]) -> np.ndarray:
    """0 below edges[0], 1 above edges[1], linear between."""
    return np.clip((values - edges[0]) / (edges[1] - edges[0]), 0.0, 1.0)
