"""Active-learning strategies: a table of scored candidates in, an ordering (with reasons) out.

A strategy is a subclass of `Strategy` that overrides only `compute_score` (higher = measure
sooner).  The base class does the rest, the same way for every strategy: candidates whose
score is not finite (NaN, ±inf) go last, in code order, with a reason saying so; equal scores
are ordered by code, so an ordering never depends on the table's row order; every pick gets
a rank (1 = measure first) and a one-line reason.  The cold start (`ColdStart`, a campaign's
first pick, before any model exists) is one too: it orders the unscored candidates by a seeded
random pick stratified by family.

    table = [Candidate("C001", "satin", sigma_brdf=-2.31, sigma={"normals": 0.04, ...}), ...]
    picks = get_strategy("sigma_brdf").select(table, k=5)

Pure: numpy only, no catalog, no torch.
"""

from __future__ import annotations

import inspect
import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from umat_al.errors import UmatError, UnknownStrategy
from umat_al.maps import MAP_BY_NAME


@dataclass(frozen=True)
class Candidate:
    """One unmeasured material with its uncertainties: σ_BRDF (a log value) and the mean σ (a
    std) of each map, keyed by the map registry's names (`umat_al.maps.MAPS`); a material not
    scored yet has NaN for σ_BRDF and no per-map σ."""

    code: str
    family: str
    sigma_brdf: float = math.nan
    sigma: Mapping[str, float] = field(default_factory=dict)
    embedding: np.ndarray | None = None


@dataclass(frozen=True)
class Pick:
    """A candidate's place in an ordering: rank 1 is measured first."""

    code: str
    family: str
    rank: int
    score: float
    reason: str


def ordinal(n: int) -> str:
    """1st, 2nd, 3rd, 4th, 11th, 12th, 13th, 21st, …"""
    suffix = "th" if 10 <= n % 100 <= 20 else {1: "st", 2: "nd", 3: "rd"}.get(n % 10, "th")
    return f"{n}{suffix}"


def _num(x: float) -> str:
    """A score with 4 significant digits and a real minus sign: the σ_BRDF of an undertrained
    model spans ~0.01 over a pool, so fewer digits print the same number for every pick."""
    return f"{x:#.4g}".rstrip(".").replace("-", "\u2212")


def _column(table: Sequence[Candidate], name: str) -> np.ndarray:
    return np.array([getattr(c, name) for c in table], dtype=np.float64)


def _map_sigma(table: Sequence[Candidate], name: str) -> np.ndarray:
    return np.array([c.sigma.get(name, math.nan) for c in table], dtype=np.float64)


class Strategy:
    """Scores in, ordering out.  Subclasses set `name`, `label` and override `compute_score` (or
    `scored`, where the reasons need more than the score); their keyword-only constructor
    arguments besides `seed` are the parameters a campaign may set (`strategy_params`).
    Nothing is kept between calls: the same table gives the same ranking."""

    name: ClassVar[str]
    #: How the score is named in reasons ("σ_BRDF", "random draw").
    label: ClassVar[str]
    #: The candidate column the score is read from (None: the score is computed otherwise).
    column: ClassVar[str | None] = None
    #: Whether it ranks by a trained model's scores; False only for the cold start, whose round
    #: picks before anything is trained.
    uses_model: ClassVar[bool] = True

    def __init__(self, *, seed: int = 0) -> None:
        self.seed = seed

    def compute_score(self, table: Sequence[Candidate]) -> np.ndarray:
        """One score per candidate (float64, shape (N,)); higher means measure sooner."""
        assert self.column is not None, f"{type(self).__name__} must override compute_score"
        return _column(table, self.column)

    def scored(self, table: Sequence[Candidate]) -> tuple[np.ndarray, list[Any]]:
        """(scores, notes): `compute_score` and, per candidate, what `explain` needs besides it."""
        return self.compute_score(table), [None] * len(table)

    def explain(self, candidate: Candidate, score: float, place: int, n: int, note: Any = None) -> str:
        """The one-line reason for a finite-scored candidate ranked `place` of `n`."""
        return f"{self.label} {_num(score)}, {ordinal(place)} highest of {n} unmeasured"

    def rank(self, table: Sequence[Candidate]) -> list[Pick]:
        """Every candidate, best first."""
        codes = [c.code for c in table]
        dupes = sorted(code for code, n in Counter(codes).items() if n > 1)
        if dupes:
            raise UmatError(f"strategy {self.name}: candidate codes must be unique; repeated: {dupes}")
        if not table:
            return []
        scores, notes = self.scored(table)
        scores = np.asarray(scores, dtype=np.float64)
        if scores.shape != (len(table),):
            raise UmatError(f"strategy {self.name}: compute_score gave shape {scores.shape} "
                            f"for {len(table)} candidates")
        finite = np.isfinite(scores)
        # Best first; ties (and the non-finite tail) in code order.
        order = sorted(range(len(table)),
                       key=lambda i: (not finite[i], -scores[i] if finite[i] else 0.0, table[i].code))
        n, n_finite = len(table), int(finite.sum())
        picks: list[Pick] = []
        for place, i in enumerate(order, start=1):
            c, s = table[i], float(scores[i])
            if finite[i]:
                reason = self.explain(c, s, place, n, notes[i])
                ties = int((scores[finite] == s).sum()) - 1
                if ties:
                    reason += f" (tied with {ties} other{'s' if ties > 1 else ''}; ties go by code)"
            else:
                reason = (f"{self.label} is {'NaN' if math.isnan(s) else s} (not finite): ranked "
                          f"after the {n_finite} scored candidates")
            picks.append(Pick(c.code, c.family, place, s, reason))
        return picks

    def select(self, table: Sequence[Candidate], k: int, *, measured: Mapping[str, int] | None = None,
               family_sizes: Mapping[str, int] | None = None) -> list[Pick]:
        """The first `k` of `rank(table)`; k larger than the table is an error.  `measured` (per
        family, the pool materials measured already) and `family_sizes` (per family, the pool's
        size) are the pool around the candidates, for the strategies that spread their picks over
        families by them (`ColdStart`); the others rank the table alone."""
        if k < 0:
            raise UmatError(f"cannot select {k} materials: k must be >= 0")
        if k > len(table):
            raise UmatError(f"cannot select {k} materials: only {len(table)} unmeasured candidates")
        return self.rank(table)[:k]


class SigmaBrdf(Strategy):
    """The paper's method: highest σ_BRDF (uncertainty in render space) first."""

    name, label, column = "sigma_brdf", "\u03c3_BRDF", "sigma_brdf"


class SigmaMap(Strategy):
    """Baseline: highest mean per-pixel σ of one map (`map`, a registry name) first; its name is
    the map's `score_column` (`umat_al.maps.MAPS`)."""

    map: ClassVar[str]

    def compute_score(self, table: Sequence[Candidate]) -> np.ndarray:
        return _map_sigma(table, self.map)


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
        sigma = _column(table, "sigma_brdf")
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
        head = f"\u03c3_BRDF {_num(sigma)}, {ordinal(place)} of {n} unmeasured after family spreading"
        if m == 0:
            return f"{head}; most uncertain {candidate.family}"
        return f"{head}; {ordinal(m + 1)} {candidate.family} (−{self.penalty * m:g} spreads)"


class ColdStart(Strategy):
    """A campaign's first pick, with no model yet: seeded random, stratified by family
    (`stratified_random`).  Not a campaign's strategy: round 0 uses it where too few pool
    materials are measured for the first budget."""

    name, label, uses_model = "cold_start", "cold start", False

    def select(self, table: Sequence[Candidate], k: int, *, measured: Mapping[str, int] | None = None,
               family_sizes: Mapping[str, int] | None = None) -> list[Pick]:
        if k > len(table):
            raise UmatError(f"cannot select {k} materials: only {len(table)} unmeasured candidates")
        return stratified_random(table, k, seed=self.seed, have=measured, sizes=family_sizes)

    def rank(self, table: Sequence[Candidate]) -> list[Pick]:
        return self.select(table, len(table))


#: The strategies a campaign may rank by (the cold start is not one of them: `COLD_START`).
STRATEGIES: dict[str, type[Strategy]] = {
    cls.name: cls for cls in (SigmaBrdf, Random, SigmaNormals, SigmaRough, SigmaSpec, SigmaBrdfDiverse)
}
#: The five strategies of the paper's experiment (Fig. 5), the method first and its baseline second.
PAPER_STRATEGIES = (SigmaBrdf.name, Random.name, SigmaNormals.name, SigmaRough.name, SigmaSpec.name)


#: The cold start's name: the strategy of a round 0 that picks before any model exists.
COLD_START = ColdStart.name
_ALL: dict[str, type[Strategy]] = {**STRATEGIES, COLD_START: ColdStart}


def strategy_class(name: str) -> type[Strategy]:
    """The strategy class registered as `name` (a campaign's strategies and the cold start);
    UnknownStrategy, listing the strategies a campaign may choose, for any other name."""
    cls = _ALL.get(name)
    if cls is None:
        raise UnknownStrategy(f"unknown strategy {name!r}; known: {', '.join(STRATEGIES)}")
    return cls


def check_campaign_strategy(name: str) -> str:
    """`name` if a campaign may rank by it; UnknownStrategy otherwise (the cold start included:
    it is round 0's pick, not a strategy to rank a pool by)."""
    if name not in STRATEGIES:
        why = " (the cold start is round 0's pick, not a campaign's strategy)" if name == COLD_START else ""
        raise UnknownStrategy(f"unknown strategy {name!r}{why}; known: {', '.join(STRATEGIES)}")
    return name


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


def stratified_random(table: Sequence[Candidate], k: int, *, seed: int,
                      have: Mapping[str, int] | None = None,
                      sizes: Mapping[str, int] | None = None) -> list[Pick]:
    """A seeded random pick of `k` candidates, spread over families in proportion to their size.

    `have` counts the materials per family that are already measured (they count towards the
    family's share); `sizes` is each family's pool size (default: its candidates plus `have`).
    Each pick goes to the family with the smallest measured fraction (ties in a seeded family
    order), and within a family candidates come in a seeded random order.  Used for the cold
    start of a campaign, before any model exists.
    """
    if k < 0 or k > len(table):
        raise UmatError(f"cannot pick {k} of {len(table)} candidates at random")
    rng = np.random.default_rng(seed)
    have = Counter(dict(have or {}))
    queues: dict[str, list[Candidate]] = {}
    for c in sorted(table, key=lambda c: c.code):
        queues.setdefault(c.family, []).append(c)
    for family in sorted(queues):
        members = queues[family]
        queues[family] = [members[i] for i in rng.permutation(len(members))]
    size = {f: (sizes or {}).get(f, len(q) + have[f]) for f, q in queues.items()}
    tiebreak = {f: i for i, f in enumerate(sorted(queues)[j] for j in rng.permutation(len(queues)))}
    picks: list[Pick] = []
    for rank in range(1, k + 1):
        family = min((f for f, q in queues.items() if q),
                     key=lambda f: (have[f] / max(size[f], 1), tiebreak[f]))
        c = queues[family].pop(0)
        have[family] += 1
        picks.append(Pick(c.code, c.family, rank, 0.0,
                          f"cold start: seeded random pick (seed {seed}) stratified by family, "
                          f"{ordinal(have[family])} of {size[family]} {family}"))
    return picks
