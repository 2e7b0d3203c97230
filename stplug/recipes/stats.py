"""Bootstrap intervals of score differences: paired over scenarios (one run each), or over
fine-tuning seeds and scenarios together (stplug ablate)."""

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
    return _interval(float(diff.mean()), means)


def seed_scenario_interval(diff: np.ndarray, seed: int = 0) -> tuple[float, float, float]:
    """Mean of diff (seeds, scenarios), already in points, and its CONFIDENCE bootstrap interval
    resampling both axes (a configuration's spread over fine-tuning seeds widens it)."""
    rng = np.random.default_rng(seed)
    n_seeds, n_scenarios = diff.shape
    means = np.empty(BOOTSTRAP_SAMPLES)
    for b in range(BOOTSTRAP_SAMPLES):
        rows = rng.integers(0, n_seeds, n_seeds)
        cols = rng.integers(0, n_scenarios, n_scenarios)
        means[b] = diff[np.ix_(rows, cols)].mean()
    return _interval(float(diff.mean()), means)


def _interval(mean: float, resampled: np.ndarray) -> tuple[float, float, float]:
    """(mean, lower, upper) with the CONFIDENCE percentile interval of the resampled means."""
    lo, hi = np.quantile(resampled, [(1 - CONFIDENCE) / 2, 1 - (1 - CONFIDENCE) / 2])
    return mean, float(lo), float(hi)
