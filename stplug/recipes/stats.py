"""Paired bootstrap intervals of score differences between two planners on the same scenarios."""

from __future__ import annotations

import numpy as np

BOOTSTRAP_SAMPLES = 2000
CONFIDENCE = 0.95
PERCENT = 100.0  # scores are fractions; differences are reported in CLS points


def paired_bootstrap(a: np.ndarray, b: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """Mean of a - b over paired scenarios and its bootstrap CONFIDENCE interval, in points (x100)."""
    diff = PERCENT * (np.asarray(a) - np.asarray(b))
    rng = np.random.default_rng(seed)
    means = diff[rng.integers(0, len(diff), (BOOTSTRAP_SAMPLES, len(diff)))].mean(axis=1)
    lo, hi = np.quantile(means, [(1 - CONFIDENCE) / 2, 1 - (1 - CONFIDENCE) / 2])
    return float(diff.mean()), float(lo), float(hi)
