"""Statistics shared by the evaluation studies: bootstrap confidence intervals and rank agreement."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def bootstrap_mean_ci(values: np.ndarray, *, seed: int, confidence: float = 0.95, resamples: int = 10_000) -> tuple[float, float, float]:
    """The mean of ``values`` (N,) and its percentile-bootstrap confidence interval (mean, low, high); seeded, so reproducible."""
    values = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(resamples, len(values)))].mean(axis=1)
    low, high = np.quantile(means, [(1 - confidence) / 2, (1 + confidence) / 2])
    return float(values.mean()), float(low), float(high)


def kendall_tau(a: npt.ArrayLike, b: npt.ArrayLike) -> float:
    """Kendall's tau-b of two scorings (N,) of the same N items: 1 when they order the items alike,
    -1 when one reverses the other; tied pairs (the paper's table has some) count as tau-b counts them."""
    from scipy.stats import kendalltau

    return float(kendalltau(np.asarray(a, dtype=float), np.asarray(b, dtype=float)).statistic)
