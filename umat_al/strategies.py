"""Active-learning strategies: a table of scored candidates in, an ordering (with reasons) out.

A strategy is a subclass of `Strategy` (`umat_al.ranking`) that overrides only `compute_score`
(higher = measure sooner).  The base class does the rest, the same way for every strategy:
candidates whose score is not finite (NaN, ±inf) go last, in code order, with a reason saying
so; equal scores are ordered by code, so an ordering never depends on the table's row order;
every pick gets a rank (1 = measure first) and a one-line reason.  A batch-aware strategy
overrides `select` instead (`umat_al.strategies_batch`: family quotas, k-means++ in embedding
space).  The cold starts (`umat_al.cold_start`: a campaign's first pick, before any model
exists) are strategies too, but not a campaign's: round 0 uses the one its `cold_start`
setting names.

This module is the registry: `STRATEGIES` (what a campaign may rank by), the paper's baselines
and `get_strategy`, which builds one with a campaign's parameters.

    table = [Candidate("C001", "satin", sigma_brdf=-2.31, sigma={"normals": 0.04, ...}), ...]
    picks = get_strategy("sigma_brdf").select(table, k=5)

Pure: numpy only, no catalog, no torch.
"""

from __future__ import annotations

import inspect
from collections.abc import Mapping, Sequence
from typing import Any, ClassVar

import numpy as np

from umat_al.cold_start import COLD_STARTS, ColdStart, TypiclustColdStart, stratified_random
from umat_al.errors import UmatError, UnknownStrategy
from umat_al.maps import MAP_BY_NAME
from umat_al.ranking import Candidate, Pick, Strategy, column_values, map_sigma, num, ordinal
from umat_al.strategies_batch import SigmaBrdfDensity, SigmaBrdfKmeanspp, SigmaBrdfProportional

__all__ = ["COLD_START", "COLD_STARTS", "PAPER_STRATEGIES", "STRATEGIES", "Candidate", "ColdStart", "Pick",
           "SigmaBrdfDensity", "SigmaBrdfKmeanspp", "SigmaBrdfProportional", "Strategy", "TypiclustColdStart",
           "check_campaign_strategy", "cold_start_name", "get_strategy", "ordinal", "strategy_class",
           "strategy_parameters", "stratified_random"]


class SigmaBrdf(Strategy):
    """The paper's method: highest σ_BRDF (uncertainty in render space) first."""

    name, label, column = "sigma_brdf", "\u03c3_BRDF", "sigma_brdf"


class SigmaMap(Strategy):
    """Baseline: highest mean per-pixel σ of one map (`map`, a registry name) first; its name is
    the map's `score_column` (`umat_al.maps.MAPS`)."""

    map: ClassVar[str]

    def compute_score(self, table: Sequence[Candidate]) -> np.ndarray:
        return map_sigma(table, self.map)


class SigmaNormals(SigmaMap):
    """Baseline: highest mean per-pixel σ of the normal map first."""

    name, label, map = MAP_BY_NAME["normals"].score_column, "\u03c3_normals", "normals"


class SigmaRough(SigmaMap):
    """Baseline: highest mean per-pixel σ of the roughness map first."""

    name, label, map = MAP_BY_NAME["roughness"].score_column, "\u03c3_rough", "roughness"


class SigmaSpec(SigmaMap):
    """Baseline: highest mean per-pixel σ of the specular map first."""

    name, label, map = MAP_BY_NAME["specular"].score_column, "\u03c3_spec", "specular"


class Random(Strategy):
    """Baseline: a seeded random order (the same seed and codes give the same order)."""

    name, label = "random", "random draw"

    def compute_score(self, table: Sequence[Candidate]) -> np.ndarray:
        # Draw per code, in code order, so the result does not depend on the table's row order.
        codes = sorted(c.code for c in table)
        draws = np.random.default_rng(self.seed).random(len(codes))
        by_code = dict(zip(codes, draws))
        return np.array([by_code[c.code] for c in table])

    def explain(self, candidate: Candidate, score: float, place: int, n: int, note: Any = None) -> str:
        return f"random draw (seed {self.seed}), {ordinal(place)} of {n} unmeasured"


class SigmaBrdfDiverse(Strategy):
    """σ_BRDF with diminishing returns per family, so one batch is not spent on one family.

    score_i = σ_BRDF_i − penalty · s · m_i, where m_i is how many candidates of the same family
    have a higher σ_BRDF and s is the spread (std) of the finite σ_BRDF values (1 if they are all
    equal).  Taking the top k of this score is the same as greedily picking the highest σ_BRDF
    with each further pick from an already-picked family costing `penalty` spreads: the most
    uncertain family still gets several picks when it stands far above the rest.
    """

    name, label = "sigma_brdf_diverse", "\u03c3_BRDF"

    def __init__(self, *, seed: int = 0, penalty: float = 1.0) -> None:
        super().__init__(seed=seed)
        if not penalty >= 0:
            raise UmatError(f"sigma_brdf_diverse: penalty {penalty} must be >= 0")
        self.penalty = penalty

    def compute_score(self, table: Sequence[Candidate]) -> np.ndarray:
        return self.scored(table)[0]

    def scored(self, table: Sequence[Candidate]) -> tuple[np.ndarray, list[Any]]:
        """Scores, and per candidate (its σ_BRDF, how many of its family rank above it)."""
        sigma = column_values(table, "sigma_brdf")
        finite = np.isfinite(sigma)
        spread = float(sigma[finite].std()) if finite.sum() > 1 else 0.0
        spread = spread if spread > 0 else 1.0
        score = np.full(len(table), np.nan)
        notes: list[Any] = [None] * len(table)
        by_family: dict[str, list[int]] = {}
        for i, c in enumerate(table):
            if finite[i]:
                by_family.setdefault(c.family, []).append(i)
        for members in by_family.values():
            members.sort(key=lambda i: (-sigma[i], table[i].code))
            for m, i in enumerate(members):
                score[i] = sigma[i] - self.penalty * spread * m
                notes[i] = (float(sigma[i]), m)
        return score, notes

    def explain(self, candidate: Candidate, score: float, place: int, n: int, note: Any = None) -> str:
        sigma, m = note
        head = f"\u03c3_BRDF {num(sigma)}, {ordinal(place)} of {n} unmeasured after family spreading"
        if m == 0:
            return f"{head}; most uncertain {candidate.family}"
        return f"{head}; {ordinal(m + 1)} {candidate.family} (−{self.penalty * m:g} spreads)"


#: The strategies a campaign may rank by (the cold starts are not among them: `COLD_STARTS`).
STRATEGIES: dict[str, type[Strategy]] = {
    cls.name: cls for cls in (SigmaBrdf, Random, SigmaNormals, SigmaRough, SigmaSpec, SigmaBrdfDiverse,
                              SigmaBrdfProportional, SigmaBrdfDensity, SigmaBrdfKmeanspp)
}
#: The five strategies of the paper's experiment (Fig. 5), the method first and its baseline second.
PAPER_STRATEGIES = (SigmaBrdf.name, Random.name, SigmaNormals.name, SigmaRough.name, SigmaSpec.name)


#: The (default) cold start's name: the strategy of a round 0 that picks before any model exists.
COLD_START = ColdStart.name
_ALL: dict[str, type[Strategy]] = {**STRATEGIES, **{cls.name: cls for cls in COLD_STARTS.values()}}


def strategy_class(name: str) -> type[Strategy]:
    """The strategy class registered as `name` (a campaign's strategies and the cold start);
    UnknownStrategy, listing the strategies a campaign may choose, for any other name."""
    cls = _ALL.get(name)
    if cls is None:
        raise UnknownStrategy(f"unknown strategy {name!r}; known: {', '.join(STRATEGIES)}")
    return cls


def check_campaign_strategy(name: str) -> str:
    """`name` if a campaign may rank by it; UnknownStrategy otherwise (the cold starts included:
    they are round 0's pick, not strategies to rank a pool by)."""
    if name not in STRATEGIES:
        why = " (the cold start is round 0's pick, not a campaign's strategy)" if name in _ALL else ""
        raise UnknownStrategy(f"unknown strategy {name!r}{why}; known: {', '.join(STRATEGIES)}")
    return name


def cold_start_name(setting: str) -> str:
    """The strategy name of the cold start a campaign's `cold_start` setting chooses
    ("stratified": `COLD_START`, "typiclust": cold_start_typiclust); UmatError listing the
    choices for any other value."""
    if not isinstance(setting, str) or setting not in COLD_STARTS:
        raise UmatError(f"setting cold_start={setting!r}: round 0's pick, before any model is trained; expected "
                        f"one of {', '.join(map(repr, COLD_STARTS))}")
    return COLD_STARTS[setting].name


def strategy_parameters(name: str) -> tuple[str, ...]:
    """The parameters strategy `name` takes (its constructor's keyword arguments besides seed)."""
    return tuple(p for p in inspect.signature(strategy_class(name).__init__).parameters if p not in ("self", "seed"))


def get_strategy(name: str, *, seed: int = 0, params: Mapping[str, Any] | None = None) -> Strategy:
    """The strategy registered as `name`, built with `params` (a campaign's `strategy_params`,
    e.g. {"penalty": 0.5} for sigma_brdf_diverse); UnknownStrategy (listing the known ones), or
    UmatError naming a parameter the strategy does not take."""
    known = strategy_parameters(name)
    unknown = sorted(set(params or {}) - set(known))
    if unknown:
        raise UmatError(f"strategy {name} takes no parameter {', '.join(map(repr, unknown))}; "
                        f"it takes: {', '.join(known) or 'none'}")
    try:
        return _ALL[name](seed=seed, **dict(params or {}))
    except (TypeError, ValueError) as e:
        raise UmatError(f"strategy {name}: bad parameters {dict(params or {})} ({e})") from None
