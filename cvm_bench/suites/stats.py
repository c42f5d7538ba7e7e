"""Robust aggregate statistics of run scores, after "Deep RL at the edge of the statistical precipice"
(Agarwal et al., 2021; the ``rliable`` library's definitions), with scipy's bootstrap.

Scores are given per method as ``{task: (runs,) array}``, each score in [0, 1] (a success rate or a
coverage fraction; the tables print them as percent). The aggregates pool every run of every task:

- ``iqm``: the interquartile mean, the mean of the middle 50% of the pooled scores
  (``scipy.stats.trim_mean(x, 0.25)``), robust to outlier runs and more efficient than the median;
- ``mean``; ``optimality_gap``: the mean shortfall from the best score 1, ``mean(max(1 - x, 0))``;
- ``probability_of_improvement(x, y)``: P(X > Y) of a random run of method x over a random run of
  method y on the same task (ties count one half), averaged over the tasks both have: the
  Mann-Whitney U statistic over n_x * n_y, per task;
- ``performance_profile``: for thresholds tau, the fraction of pooled runs scoring above tau.

Confidence intervals are 95% stratified-bootstrap percentile intervals: ``scipy.stats.bootstrap``
with one sample per task (per task and method for the probability of improvement), each resampled
with replacement on its own, so every bootstrap replicate keeps each task's number of runs (the
stratified bootstrap of rliable). Seeded: the same scores give the same intervals.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["BOOTSTRAP_SAMPLES", "CONFIDENCE", "Interval", "aggregate", "iqm", "mean", "optimality_gap",
           "performance_profile", "probability_of_improvement", "stratified_interval"]

BOOTSTRAP_SAMPLES = 2000  # bootstrap replicates per interval (rliable's default is 2000 as well)
CONFIDENCE = 0.95
_SEED = 0  # every interval is seeded: the same scores always give the same table


@dataclass(frozen=True)
class Interval:
    """A point estimate and its confidence interval [low, high]; ``runs``: the scores behind it."""

    value: float
    low: float
    high: float
    runs: int

    def overlaps(self, other: Interval) -> bool:
        return self.low <= other.high and other.low <= self.high


def iqm(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """The interquartile mean along ``axis`` (the mean of the middle 50%; a quarter trimmed at each end)."""
    from scipy.stats import trim_mean

    return trim_mean(x, 0.25, axis=axis)


def mean(x: np.ndarray, axis: int = -1) -> np.ndarray:
    return np.mean(x, axis=axis)


def optimality_gap(x: np.ndarray, axis: int = -1, gamma: float = 1.0) -> np.ndarray:
    """Mean shortfall from ``gamma`` (the best score): ``mean(max(gamma - x, 0))``."""
    return np.mean(np.maximum(gamma - x, 0.0), axis=axis)


AGGREGATES: dict[str, Callable[..., np.ndarray]] = {"iqm": iqm, "mean": mean, "optimality_gap": optimality_gap}


def _samples(scores: Mapping[str, Sequence[float]]) -> list[np.ndarray]:
    out = [np.asarray(v, dtype=np.float64).reshape(-1) for _, v in sorted(scores.items())]
    out = [v[np.isfinite(v)] for v in out]
    return [v for v in out if v.size]


def stratified_interval(samples: Sequence[np.ndarray], statistic: Callable[..., np.ndarray],
                        n_resamples: int = BOOTSTRAP_SAMPLES, seed: int = _SEED) -> Interval:
    """``statistic(*samples)`` and its 95% percentile interval under the stratified bootstrap (each sample
    resampled on its own). ``statistic`` takes the samples (each with a trailing resample axis when
    vectorised by scipy) and returns a scalar per replicate. A statistic that cannot vary (every sample of one
    run, or all values equal) gets the degenerate interval [value, value]."""
    from scipy.stats import bootstrap

    samples = [np.asarray(s, dtype=np.float64) for s in samples]
    value = float(statistic(*samples))
    runs = int(sum(s.size for s in samples))
    if all(s.size < 2 or np.ptp(s) == 0 for s in samples):
        return Interval(value, value, value, runs)
    # a one-run sample resamples to itself: scipy refuses it, so it is put back into every replicate
    varied = [i for i, x in enumerate(samples) if x.size >= 2]

    def replicate(*drawn: np.ndarray, axis: int = -1) -> np.ndarray:
        lead = drawn[0].shape[:-1]
        full = [np.broadcast_to(x, (*lead, x.size)) for x in samples]
        for i, d in zip(varied, drawn):
            full[i] = d
        return statistic(*full, axis=axis)

    res = bootstrap([samples[i] for i in varied], replicate, n_resamples=n_resamples, confidence_level=CONFIDENCE,
                    method="percentile", vectorized=True, paired=False, axis=-1, rng=np.random.default_rng(seed))
    low, high = float(res.confidence_interval.low), float(res.confidence_interval.high)
    return Interval(value, min(low, value), max(high, value), runs)


def _pooled(fn: Callable[..., np.ndarray]) -> Callable[..., np.ndarray]:
    """A statistic over the samples pooled along their last axis (vectorised: leading resample axes kept)."""
    def stat(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
        return fn(np.concatenate(samples, axis=axis), axis=axis)

    return stat


def aggregate(scores: Mapping[str, Sequence[float]], n_resamples: int = BOOTSTRAP_SAMPLES) -> dict[str, Interval]:
    """IQM, mean and optimality gap of one method's runs over its tasks ({task: scores in [0, 1]}), each with its
    stratified-bootstrap interval; {} when there is no finite score."""
    samples = _samples(scores)
    if not samples:
        return {}
    return {name: stratified_interval(samples, _pooled(fn), n_resamples) for name, fn in AGGREGATES.items()}


def _prob_improvement(*samples: np.ndarray, axis: int = -1) -> np.ndarray:
    """Mean over tasks of P(X > Y) + P(X = Y) / 2; samples alternate x_task, y_task."""
    out = []
    for x, y in zip(samples[::2], samples[1::2]):
        gt = (x[..., :, None] > y[..., None, :]).mean(axis=(-2, -1))
        eq = (x[..., :, None] == y[..., None, :]).mean(axis=(-2, -1))
        out.append(gt + 0.5 * eq)
    return np.mean(np.stack(out, axis=0), axis=0)


def probability_of_improvement(x: Mapping[str, Sequence[float]], y: Mapping[str, Sequence[float]],
                               n_resamples: int = BOOTSTRAP_SAMPLES) -> Interval | None:
    """P(a run of x beats a run of y on the same task), averaged over the tasks both have, with its stratified
    bootstrap interval (x's and y's runs of every task resampled on their own); None without a common task."""
    tasks = sorted(t for t in set(x) & set(y) if len(_samples({t: x[t]})) and len(_samples({t: y[t]})))
    if not tasks:
        return None
    samples = []
    for t in tasks:
        samples += [_samples({t: x[t]})[0], _samples({t: y[t]})[0]]
    return stratified_interval(samples, _prob_improvement, n_resamples)


def performance_profile(scores: Mapping[str, Sequence[float]], taus: np.ndarray) -> np.ndarray:
    """The fraction of the pooled runs scoring above each threshold of ``taus``: (len(taus),)."""
    samples = _samples(scores)
    if not samples:
        return np.full(len(taus), math.nan)
    pooled = np.concatenate(samples)
    return (pooled[None, :] > np.asarray(taus, dtype=np.float64)[:, None]).mean(axis=1)
