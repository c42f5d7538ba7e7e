"""The leaderboard's robust statistics against hand-computed values (cvm_bench.suites.stats)."""

import numpy as np
import pytest

from cvm_bench.suites import stats


def test_iqm_mean_and_gap_pool_every_run_of_every_task():
    scores = {"a": [0.0, 0.2, 0.4, 1.0], "b": [0.1, 0.3, 0.5, 0.9]}
    pooled = sorted(sum(scores.values(), []))
    agg = stats.aggregate(scores, n_resamples=500)
    assert agg["iqm"].value == pytest.approx(np.mean(pooled[2:6]))  # 8 runs: the middle 4
    assert agg["mean"].value == pytest.approx(np.mean(pooled))
    assert agg["optimality_gap"].value == pytest.approx(np.mean([1 - x for x in pooled]))
    for iv in agg.values():
        assert iv.low <= iv.value <= iv.high and iv.runs == 8 and iv.low < iv.high
    assert stats.aggregate(scores, n_resamples=500) == agg  # seeded
    assert stats.aggregate({"a": [np.nan]}) == {}


def test_the_bootstrap_is_stratified_by_task():
    """A task whose runs all score 1 and one whose runs all score 0: every replicate keeps 4 runs of each
    (stratified), so the pooled mean is exactly 0.5 in all of them; an unstratified bootstrap would vary."""
    iv = stats.aggregate({"easy": [1.0] * 4, "hard": [0.0] * 4, "mid": [0.4, 0.6]}, n_resamples=500)["mean"]
    assert iv.value == pytest.approx(0.5) and 0.45 < iv.low <= iv.high < 0.55
    one = stats.aggregate({"a": [0.2, 0.6], "b": [0.5]}, n_resamples=500)["mean"]  # a one-run task stays in
    # the replicates of a: (0.2, 0.2), (0.2, 0.6), (0.6, 0.6), each with b's 0.5: pooled means 0.9/3 .. 1.7/3
    assert one.value == pytest.approx(1.3 / 3) and one.low == pytest.approx(0.9 / 3) and one.high == pytest.approx(1.7 / 3)


def test_probability_of_improvement_counts_pairs_per_task():
    x = {"t1": [0.9, 0.8], "t2": [0.1, 0.5]}
    y = {"t1": [0.1, 0.85], "t2": [0.5, 0.2], "t3": [0.3, 0.3]}
    # t1: pairs (0.9>0.1, 0.9>0.85, 0.8>0.1, 0.8<0.85) = 3/4; t2: (0.1<0.5, 0.1<0.2, 0.5=0.5, 0.5>0.2) = 1.5/4
    p = stats.probability_of_improvement(x, y, n_resamples=500)
    assert p.value == pytest.approx((0.75 + 0.375) / 2) and p.low <= p.value <= p.high and p.runs == 8
    q = stats.probability_of_improvement(y, x, n_resamples=500)
    assert p.value + q.value == pytest.approx(1.0)
    assert stats.probability_of_improvement(x, x, n_resamples=200).value == pytest.approx(0.5)
    assert stats.probability_of_improvement({"a": [1.0]}, {"b": [0.0]}) is None


def test_performance_profile_is_the_fraction_above_each_threshold():
    prof = stats.performance_profile({"a": [0.1, 0.5], "b": [0.5, 0.9]}, np.array([0.0, 0.1, 0.5, 0.89, 1.0]))
    assert prof.tolist() == [1.0, 0.75, 0.25, 0.25, 0.0]
