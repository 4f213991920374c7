"""Statistics shared by the evaluation studies."""

from __future__ import annotations

import numpy as np


def bootstrap_mean_ci(values: np.ndarray, *, seed: int, confidence: float = 0.95, resamples: int = 10_000) -> tuple[float, float, float]:
    """The mean of ``values`` (N,) and its percentile-bootstrap confidence interval (mean, low, high); seeded, so reproducible."""
    values = np.asarray(values, dtype=float)
    rng = np.random.default_rng(seed)
    means = values[rng.integers(0, len(values), size=(resamples, len(values)))].mean(axis=1)
    low, high = np.quantile(means, [(1.0 - confidence) / 2.0, (1.0 + confidence) / 2.0])
    return float(values.mean()), float(low), float(high)
