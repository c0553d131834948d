"""sim.stats: the subject-cluster bootstrap."""

from __future__ import annotations

import math

import numpy as np
import pytest

from iiwa_comanip.sim.stats import Interval, cluster_bootstrap


def test_one_value_per_subject_matches_the_normal_theory_interval() -> None:
    """Large sample, one value per cluster: the percentile bootstrap of the mean is close to the textbook
    interval mean +- 1.96 s / sqrt(n) (s with ddof = 1)."""
    rng = np.random.default_rng(1)
    x = rng.normal(3.0, 2.0, 400)
    iv = cluster_bootstrap([[v] for v in x], seed=2)
    half = 1.96 * np.std(x, ddof=1) / math.sqrt(len(x))
    assert iv.mean == pytest.approx(float(np.mean(x)))
    assert iv.lo == pytest.approx(iv.mean - half, abs=0.1 * half)
    assert iv.hi == pytest.approx(iv.mean + half, abs=0.1 * half)
    assert (iv.n, iv.clusters, iv.level) == (400, 400, 0.95)


def test_clusters_are_resampled_whole() -> None:
    """Two identical runs per subject carry no more information than one: the same interval, where a naive
    bootstrap over the 2n runs would be narrower by about sqrt(2)."""
    rng = np.random.default_rng(3)
    x = rng.normal(0.0, 1.0, 30)
    one = cluster_bootstrap([[v] for v in x], seed=4)
    two = cluster_bootstrap([[v, v] for v in x], seed=4)
    assert (two.lo, two.hi) == pytest.approx((one.lo, one.hi))
    naive = cluster_bootstrap([[v] for v in np.repeat(x, 2)], seed=4)
    assert (naive.hi - naive.lo) < 0.8 * (one.hi - one.lo)


def test_pooled_mean_weights_every_run() -> None:
    iv = cluster_bootstrap([[1.0, 1.0, 1.0], [4.0]], seed=0)
    assert iv.mean == pytest.approx(7.0 / 4.0)
    assert 1.0 <= iv.lo <= iv.mean <= iv.hi <= 4.0


def test_seeded_nan_dropped_and_degenerate_cases() -> None:
    data = [[0.1, math.nan], [0.3], [math.nan], [0.2, 0.4]]
    a, b = cluster_bootstrap(data, seed=7), cluster_bootstrap(data, seed=7)
    assert a == b and a.n == 4 and a.clusters == 3
    const = cluster_bootstrap([[2.0], [2.0], [2.0]])
    assert (const.mean, const.lo, const.hi) == (2.0, 2.0, 2.0)
    empty = cluster_bootstrap([[math.nan], []])
    assert math.isnan(empty.mean) and empty.n == 0 and empty.text() == "n/a"
    with pytest.raises(ValueError):
        cluster_bootstrap([[1.0]], level=1.0)


def test_interval_sides() -> None:
    assert Interval(1.0, 0.5, 1.5, 3, 3).excludes_zero() == 1
    assert Interval(-1.0, -1.5, -0.5, 3, 3).excludes_zero() == -1
    assert Interval(0.1, -0.1, 0.3, 3, 3).excludes_zero() == 0
    assert Interval(math.nan, math.nan, math.nan, 0, 0).excludes_zero() == 0
    assert Interval(1.23456, 1.0, 1.5, 3, 3).text(2, "s") == "1.23 [1.00, 1.50] s"
