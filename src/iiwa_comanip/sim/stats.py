"""Bootstrap confidence intervals for the simulated experiment (issue #15, item 3).

The unit of resampling is the **subject** (a cluster): each subject carries the part on both routes,
so the two runs of a subject are not independent. For values ``x_{s,r}`` (subject ``s``, run ``r``) the
statistic is the pooled mean ``Σ_s Σ_r x_{s,r} / Σ_s n_s``; a bootstrap replicate draws ``S`` subjects with
replacement (all of each drawn subject's runs) and recomputes it. The interval is the percentile
interval of ``n_boot`` replicates: ``[q_{(1−level)/2}, q_{(1+level)/2}]``. With one value per subject this
is the ordinary bootstrap of the mean.

A *paired* difference (A/B on the same subjects and seeds) is the same statistic over the per-run
differences ``x^B_{s,r} − x^A_{s,r}``, so the subject-to-subject spread that both sides share cancels.

Seeded (``numpy.random.Generator``): the same inputs and seed give the same interval.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["Interval", "cluster_bootstrap", "N_BOOT"]

#: bootstrap replicates per interval
N_BOOT = 10_000


@dataclass(frozen=True)
class Interval:
    """A statistic with its bootstrap interval: ``mean`` and ``[lo, hi]`` at ``level``; ``n`` values from
    ``clusters`` subjects (NaN everywhere when there is no value)."""

    mean: float
    lo: float
    hi: float
    n: int
    clusters: int
    level: float = 0.95

    def excludes_zero(self) -> int:
        """+1 if the whole interval is above 0, −1 if below, 0 if it contains 0 (or is undefined)."""
        if not (math.isfinite(self.lo) and math.isfinite(self.hi)):
            return 0
        return 1 if self.lo > 0.0 else (-1 if self.hi < 0.0 else 0)

    def text(self, digits: int = 3, unit: str = "") -> str:
        """``mean [lo, hi] unit`` (``n/a`` without values)."""
        if not math.isfinite(self.mean):
            return "n/a"
        u = f" {unit}" if unit else ""
        return f"{self.mean:.{digits}f} [{self.lo:.{digits}f}, {self.hi:.{digits}f}]{u}"


def cluster_bootstrap(clusters: Sequence[Sequence[float]], *, seed: int = 0, n_boot: int = N_BOOT,
                      level: float = 0.95) -> Interval:
    """The pooled mean of ``clusters`` (one sequence of values per subject; NaN values dropped) and its
    percentile bootstrap interval over subjects (module docstring)."""
    if not 0.0 < level < 1.0:
        raise ValueError(f"level = {level!r}: must be in (0, 1)")
    if n_boot < 1:
        raise ValueError(f"n_boot = {n_boot!r}: must be >= 1")
    kept = [[float(v) for v in c if math.isfinite(float(v))] for c in clusters]
    kept = [c for c in kept if c]
    n = sum(len(c) for c in kept)
    if n == 0:
        return Interval(math.nan, math.nan, math.nan, 0, 0, level)
    sums = np.array([sum(c) for c in kept])
    counts = np.array([len(c) for c in kept], dtype=float)
    mean = float(sums.sum() / counts.sum())
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(kept), size=(n_boot, len(kept)))
    reps = sums[idx].sum(axis=1) / counts[idx].sum(axis=1)
    lo, hi = np.quantile(reps, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return Interval(mean, float(lo), float(hi), n, len(kept), level)
