"""Summaries over seeds and test materials: means and spreads, intervals, where a curve reaches a level.

Pure functions of plain numbers (no catalog): `pipelines.comparison` applies them to rounds.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from pipelines.formatting import is_number

BOOTSTRAP = 2000
#: Two-sided 95% quantiles of Student's t by degrees of freedom (beyond 30: 1.96 + 2.4/df, within 0.002).
_T975 = (12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
         2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042)


def over_seeds(by_seed: dict[str, Any]) -> dict[str, Any]:
    """A metric's values seed by seed -> mean, sd (n − 1), min, max, n; the non-finite ones left out."""
    kept = {seed: float(v) for seed, v in by_seed.items() if is_number(v)}
    a = np.array(list(kept.values()), dtype=np.float64)
    if not len(a):
        return {"mean": None, "sd": None, "min": None, "max": None, "n": 0, "by_seed": {}}
    return {"mean": float(a.mean()), "sd": float(a.std(ddof=1)) if len(a) > 1 else None, "min": float(a.min()),
            "max": float(a.max()), "n": len(a), "by_seed": kept}


def t_interval(stats: dict[str, Any]) -> list[float] | None:
    """The 95% t-interval of the mean of `over_seeds` values (None with fewer than 2)."""
    n = stats["n"]
    if n < 2:
        return None
    df = n - 1
    t = _T975[df - 1] if df <= len(_T975) else 1.96 + 2.4 / df
    half = t * stats["sd"] / math.sqrt(n)
    return [stats["mean"] - half, stats["mean"] + half]


def bootstrap_mean(groups: list[np.ndarray]) -> list[float] | None:
    """95% bootstrap interval of the mean over groups of each group's mean (seeded).

    A group is one seed's per-material values; each draw resamples the materials within every
    group, so each seed keeps its weight.  None with fewer than 2 values in all.
    """
    groups = [g[np.isfinite(g)] for g in (np.asarray(g, dtype=np.float64) for g in groups)]
    groups = [g for g in groups if len(g)]
    if sum(len(g) for g in groups) < 2:
        return None
    rng = np.random.default_rng(0)
    draws = np.zeros(BOOTSTRAP)
    for g in groups:
        draws += g[rng.integers(0, len(g), (BOOTSTRAP, len(g)))].mean(axis=1)
    lo, hi = (float(v) for v in np.percentile(draws / len(groups), [2.5, 97.5]))
    return [lo, hi]


def excludes_zero(interval: list[float] | None) -> bool:
    """Whether an interval [lo, hi] lies wholly on one side of 0 (False for no interval)."""
    return interval is not None and (interval[0] > 0 or interval[1] < 0)


def paired_differences(mine: dict | None, theirs: dict | None, metric: str) -> np.ndarray:
    """Per-material differences mine − theirs of `metric`, over the materials both have."""
    codes = sorted(set(mine or {}) & set(theirs or {}))
    d = np.array([mine[c][metric] - theirs[c][metric] for c in codes
                  if is_number(mine[c].get(metric)) and is_number(theirs[c].get(metric))], dtype=np.float64)
    return d[np.isfinite(d)]


def paired_ci(mine: dict | None, theirs: dict | None, metric: str) -> dict[str, Any]:
    """One seed: the 95% bootstrap interval of the mean per-material difference (mine − theirs)
    over the test materials both were evaluated on, and whether it excludes 0 ("clear").
    {} where there are fewer than 2 per-material values."""
    d = paired_differences(mine, theirs, metric)
    ci = bootstrap_mean([d])
    if ci is None:
        return {}
    return {"diff": float(d.mean()), "ci": ci, "clear": excludes_zero(ci), "n": len(d)}


def match_share(curve: list[tuple[float, float]], target: float, *, lower: bool = True) -> float | None:
    """The smallest budget at which `curve` (budget, value) first reaches `target`, linearly
    interpolated between its points; None when it never does."""
    prev = None
    for budget, value in sorted((b, v) for b, v in curve if is_number(v)):
        if (value <= target) if lower else (value >= target):
            if prev is None:
                return float(budget)
            b0, v0 = prev
            return float(b0 + (target - v0) * (budget - b0) / (value - v0))
        prev = (budget, value)
    return None
