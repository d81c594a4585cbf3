"""What every strategy shares: a candidate (an unmeasured material with its scores), a pick (its
place in an ordering, with a one-line reason) and the `Strategy` base that turns scores into an
ordering.  The strategies themselves, and the registry a campaign names them by, are
`umat_al.strategies`.

Pure: numpy only, no catalog, no torch.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from umat_al.errors import UmatError


@dataclass(frozen=True)
class Candidate:
    """One unmeasured material with its uncertainties: σ_BRDF (a log value) and the mean σ (a
    std) of each map, keyed by the map registry's names (`umat_al.maps.MAPS`); a material not
    scored yet has NaN for σ_BRDF and no per-map σ."""

    code: str
    family: str
    sigma_brdf: float = math.nan
    sigma: Mapping[str, float] = field(default_factory=dict)
    #: The scan's feature vector (`Generator.embed`, recorded when the round scored it); None where
    #: the round recorded none (scored before embeddings were kept, or not scored).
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


def num(x: float) -> str:
    """A score with 4 significant digits and a real minus sign: the σ_BRDF of an undertrained
    model spans ~0.01 over a pool, so fewer digits print the same number for every pick."""
    return f"{x:#.4g}".rstrip(".").replace("-", "\u2212")


def column_values(table: Sequence[Candidate], name: str) -> np.ndarray:
    return np.array([getattr(c, name) for c in table], dtype=np.float64)


def map_sigma(table: Sequence[Candidate], name: str) -> np.ndarray:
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
    #: Whether it reads `Candidate.embedding` (the pipeline then fills it where it can).
    needs_embeddings: ClassVar[bool] = False

    def __init__(self, *, seed: int = 0) -> None:
        self.seed = seed

    def compute_score(self, table: Sequence[Candidate]) -> np.ndarray:
        """One score per candidate (float64, shape (N,)); higher means measure sooner."""
        assert self.column is not None, f"{type(self).__name__} must override compute_score"
        return column_values(table, self.column)

    def scored(self, table: Sequence[Candidate]) -> tuple[np.ndarray, list[Any]]:
        """(scores, notes): `compute_score` and, per candidate, what `explain` needs besides it."""
        return self.compute_score(table), [None] * len(table)

    def explain(self, candidate: Candidate, score: float, place: int, n: int, note: Any = None) -> str:
        """The one-line reason for a finite-scored candidate ranked `place` of `n`."""
        return f"{self.label} {num(score)}, {ordinal(place)} highest of {n} unmeasured"

    def rank(self, table: Sequence[Candidate]) -> list[Pick]:
        """Every candidate, best first."""
        check_codes(table, self.name)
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
        check_k(table, k)
        return self.rank(table)[:k]


def check_codes(table: Sequence[Candidate], strategy: str) -> None:
    """UmatError naming the codes that occur more than once in `table`."""
    dupes = sorted(code for code, n in Counter(c.code for c in table).items() if n > 1)
    if dupes:
        raise UmatError(f"strategy {strategy}: candidate codes must be unique; repeated: {dupes}")


def check_k(table: Sequence[Candidate], k: int) -> None:
    """UmatError unless 0 <= k <= len(table): a batch cannot be larger than the candidates."""
    if k < 0:
        raise UmatError(f"cannot select {k} materials: k must be >= 0")
    if k > len(table):
        raise UmatError(f"cannot select {k} materials: only {len(table)} unmeasured candidates")


def embedding_matrix(table: Sequence[Candidate]) -> tuple[np.ndarray, np.ndarray]:
    """(X, usable): the candidates' embeddings as rows of a float64 matrix (N, D) and which rows
    are usable (an embedding of the common length, every value finite); unusable rows are 0."""
    vectors = [None if c.embedding is None else np.asarray(c.embedding, dtype=np.float64).ravel() for c in table]
    lengths = Counter(len(v) for v in vectors if v is not None and len(v))
    dim = lengths.most_common(1)[0][0] if lengths else 0
    usable = np.array([v is not None and len(v) == dim and dim > 0 and bool(np.isfinite(v).all()) for v in vectors],
                      dtype=bool)
    x = np.zeros((len(table), dim))
    for i in np.flatnonzero(usable):
        x[i] = vectors[i]
    return x, usable
