"""σ_BRDF strategies for an unequal archive: picks that follow the pool's families, prefer the
typical scan, and do not spend one batch on near-duplicates (issue 22, point 3).

- `SigmaBrdfProportional`: top σ_BRDF within family quotas proportional to the families' shares.
- `SigmaBrdfDensity`: σ_BRDF weighted by how typical the scan is of the pool (information
  density, Settles & Craven 2008), in the model's embedding space.
- `SigmaBrdfKmeanspp`: a batch by k-means++ seeding in embedding space weighted by σ_BRDF (the
  regression analogue of BADGE, Ash et al. 2020).

The embeddings are the round's (`Candidate.embedding`: `Generator.embed` of each scan, recorded
as it was scored).  Where a scored candidate has none (a round scored before they were kept) or
one with NaN, the embedding strategies fall back to plain σ_BRDF order, every reason saying
so, rather than rank some candidates by a quantity the others lack.

Pure: numpy only, no catalog, no torch.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from umat_al.errors import UmatError
from umat_al.ranking import (Candidate, Pick, Strategy, check_codes, check_k, column_values, embedding_matrix, num,
                             ordinal)

SIGMA = "\u03c3_BRDF"


def _percent(share: float) -> str:
    return f"{100 * share:.0f}%" if share >= 0.01 else f"{100 * share:.2g}%"


def _by_sigma(table: Sequence[Candidate], indices) -> list[int]:
    """`indices` by σ_BRDF, highest first; not finite last; ties (and the not finite) by code."""
    sigma = column_values(table, "sigma_brdf")
    return sorted(indices, key=lambda i: (not math.isfinite(sigma[i]),
                                          -sigma[i] if math.isfinite(sigma[i]) else 0.0, table[i].code))


def _sigma_text(value: float) -> str:
    return f"{SIGMA} {num(value)}" if math.isfinite(value) else \
        f"{SIGMA} is {'NaN' if math.isnan(value) else value} (not finite)"


def apportion(k: int, weights: Mapping[str, int], capacity: Mapping[str, int]) -> dict[str, int]:
    """`k` seats over the keys of `weights` in proportion to them, by largest remainder (Hamilton):
    each key first gets floor(k·w/W), then one more each for the keys with the largest remainders
    (k·w mod W, exact integers), ties to the larger weight, then the key in alphabetical order.
    A key whose seats exceed its `capacity` keeps its capacity, and the seats left over are
    apportioned again, by the same rule, among the others.  Requires k <= sum(capacity)."""
    seats = {f: 0 for f in weights}
    left = k
    open_ = [f for f in sorted(weights) if capacity[f] > 0 and weights[f] > 0]
    while left > 0 and open_:
        total = sum(weights[f] for f in open_)
        share = {f: left * weights[f] // total for f in open_}
        rest = left - sum(share.values())
        for f in sorted(open_, key=lambda f: (-(left * weights[f] % total), -weights[f], f))[:rest]:
            share[f] += 1
        over = [f for f in open_ if seats[f] + share[f] > capacity[f]]
        if not over:
            return {f: seats[f] + share.get(f, 0) for f in seats}
        for f in over:
            left -= capacity[f] - seats[f]
            seats[f] = capacity[f]
        open_ = [f for f in open_ if f not in over]
    for f in sorted(weights):  # keys of weight 0 take what no weighted key could
        take = min(left, capacity[f] - seats[f])
        seats[f], left = seats[f] + take, left - take
    return seats


class SigmaBrdfProportional(Strategy):
    """Top σ_BRDF within family quotas proportional to each family's share, so the picks follow
    the family distribution the lab will scan (issue 22: σ_BRDF piles its picks onto rare, hard
    families while the test split and the lab's future scans follow the pool's frequencies).

    `share` = "unmeasured" (the default, what the issue asks): a family's weight is its number of
    unmeasured candidates (the table itself), so `select` needs neither `measured` nor
    `family_sizes`, and a family already measured beyond its share has fewer candidates left and
    gets less.  These quotas never exceed a family's candidates.  `share` = "pool": its weight is
    its pool size (`family_sizes`; where absent, its candidates plus `measured`), the picks of
    each batch following the whole pool's frequencies.  Quotas by largest remainder (`apportion`:
    ties to the larger family, then by name); a family whose quota exceeds its candidates gives
    the rest to the others by the same rule.  Within a family, highest σ_BRDF first (not finite
    last, ties by code); the batch is in σ_BRDF order across families.
    """

    name, label = "sigma_brdf_proportional", SIGMA
    SHARES = ("unmeasured", "pool")

    def __init__(self, *, seed: int = 0, share: str = "unmeasured") -> None:
        super().__init__(seed=seed)
        if share not in self.SHARES:
            raise UmatError(f"{self.name}: share {share!r}: expected one of {', '.join(self.SHARES)}")
        self.share = share

    def select(self, table: Sequence[Candidate], k: int, *, measured: Mapping[str, int] | None = None,
               family_sizes: Mapping[str, int] | None = None) -> list[Pick]:
        check_k(table, k)
        check_codes(table, self.name)
        members: dict[str, list[int]] = {}
        for i, c in enumerate(table):
            members.setdefault(c.family, []).append(i)
        count = {f: len(m) for f, m in members.items()}
        if self.share == "pool":
            weight = {f: int((family_sizes or {}).get(f, count[f] + (measured or {}).get(f, 0))) for f in members}
            whose = "pool"
        else:
            weight, whose = count, "unmeasured pool"
        quota = apportion(k, weight, count)
        total = max(sum(weight.values()), 1)
        chosen: list[tuple[int, int]] = []  # (candidate, place within its family's quota)
        for f, m in members.items():
            chosen += [(i, place) for place, i in enumerate(_by_sigma(table, m)[:quota[f]], start=1)]
        order = {i: r for r, i in enumerate(_by_sigma(table, [i for i, _ in chosen]))}
        chosen.sort(key=lambda t: order[t[0]])
        sigma = column_values(table, "sigma_brdf")
        picks = []
        for rank, (i, place) in enumerate(chosen, start=1):
            f = table[i].family
            why = f"{f} is {_percent(weight[f] / total)} of the {whose}"
            if k * weight[f] > count[f] * total:
                why += f"; capped at its {count[f]} candidates"
            picks.append(Pick(table[i].code, f, rank, float(sigma[i]),
                              f"{_sigma_text(sigma[i])}, {ordinal(place)} of {f}'s quota of {quota[f]} ({why})"))
        return picks

    def rank(self, table: Sequence[Candidate]) -> list[Pick]:
        return self.select(table, len(table))


def _fallback(table: Sequence[Candidate], usable: np.ndarray, strategy: str) -> str | None:
    """Why `strategy` cannot use the embeddings (a scored candidate without a usable one), or None."""
    sigma = column_values(table, "sigma_brdf")
    bad = [c.code for c, s, ok in zip(table, sigma, usable) if math.isfinite(s) and not ok]
    if not bad:
        return None
    n = int(np.isfinite(sigma).sum())
    return (f"{strategy} fell back to {SIGMA} order: {len(bad)} of {n} scored candidates have no usable "
            f"embedding ({', '.join(sorted(bad)[:3])}{', …' if len(bad) > 3 else ''}; none recorded, or NaN)")


class SigmaBrdfDensity(Strategy):
    """σ_BRDF weighted by how typical the scan is of the pool (information density, Settles &
    Craven 2008): score = σ_BRDF + beta · log(density), ranked highest first.

    density_i = mean over every candidate j with an embedding (i included) of (1 + cos(z_i, z_j)) / 2,
    z the embeddings centred on their mean over those candidates: cosine similarity mapped to
    [0, 1], so density is in (0, 1] (a unit vector's similarity to itself is 1) and its log is
    finite.  Centred, because the pooled features of a generator share a large common component:
    uncentred, the median cosine between two scans of a 42-scan synthetic library was 0.98 to
    0.996 for untrained tiny generators (0.94 to 0.96 for small ones), and the density says
    little.  The mean is one dot product per candidate, (1 + ẑ_i · mean_j ẑ_j) / 2: no N×N matrix.

    Why a sum of logs: σ_BRDF is already a log (of a render-space std), and can be negative, so
    Settles & Craven's product uncertainty × density^beta would reward a *less* typical scan
    whenever σ_BRDF < 0.  Its logarithm, σ_BRDF + beta · log density, ranks exactly as the
    product of the positive uncertainty exp(σ_BRDF) with density^beta does: monotone in both,
    beta = 0 is plain σ_BRDF, and beta = 1 lets halving the density cost what halving the
    uncertainty costs.
    """

    name, label, needs_embeddings = "sigma_brdf_density", SIGMA, True

    def __init__(self, *, seed: int = 0, beta: float = 1.0) -> None:
        super().__init__(seed=seed)
        if not (isinstance(beta, (int, float)) and math.isfinite(beta) and beta >= 0):
            raise UmatError(f"{self.name}: beta {beta!r} must be a number >= 0")
        self.beta = float(beta)

    def compute_score(self, table: Sequence[Candidate]) -> np.ndarray:
        return self.scored(table)[0]

    def scored(self, table: Sequence[Candidate]) -> tuple[np.ndarray, list[Any]]:
        """Scores, and per candidate (σ_BRDF, density, its place by density, how many) or the fallback's reason."""
        sigma = column_values(table, "sigma_brdf")
        x, usable = embedding_matrix(table)
        why = _fallback(table, usable, self.name)
        if why is not None:
            return sigma, [("fallback", why)] * len(table)
        density = np.full(len(table), np.nan)
        if usable.any():
            z = x[usable] - x[usable].mean(axis=0)
            norm = np.linalg.norm(z, axis=1, keepdims=True)
            unit = np.divide(z, norm, out=np.zeros_like(z), where=norm > 0)
            density[usable] = (1.0 + unit @ unit.mean(axis=0)) / 2.0
            if usable.sum() == 1:
                density[usable] = 1.0
        with np.errstate(divide="ignore", invalid="ignore"):
            score = sigma + self.beta * np.log(density)
        place = {i: r for r, i in enumerate(sorted(np.flatnonzero(usable), key=lambda i: (-density[i], table[i].code)),
                                            start=1)}
        notes = [(float(sigma[i]), float(density[i]), place.get(i), int(usable.sum())) for i in range(len(table))]
        return score, notes

    def explain(self, candidate: Candidate, score: float, place: int, n: int, note: Any = None) -> str:
        if note[0] == "fallback":
            return f"{SIGMA} {num(score)}, {ordinal(place)} highest of {n} unmeasured; {note[1]}"
        sigma, density, typical, pooled = note
        return (f"{SIGMA} {num(sigma)} + {self.beta:g}·log density {num(density)} = {num(score)}, {ordinal(place)} "
                f"of {n} unmeasured; {'the' if typical == 1 else ordinal(typical)} most typical of {pooled}")


class SigmaBrdfKmeanspp(Strategy):
    """A batch by k-means++ seeding in embedding space weighted by σ_BRDF (the regression
    analogue of BADGE, Ash et al. 2020), so one batch does not spend itself on near-duplicates.

    The first pick is the highest σ_BRDF (ties by code).  Each next one is drawn (seeded, over
    the candidates in code order) with probability ∝ w_i · D_i², D_i the Euclidean distance of
    its embedding to the nearest pick so far and w_i = exp((σ_BRDF_i − max σ_BRDF) /
    (temperature · s)), s the spread (std) of the finite σ_BRDF values (1 if they are all
    equal).  Since σ_BRDF is a log, w is the uncertainty relative to the most uncertain
    candidate, measured in spreads: exp(σ_BRDF) alone would make every weight ≈ 1 for a model
    whose σ_BRDF spans 0.01 over the pool, leaving distance alone to choose; in spreads, a
    candidate one spread below the top is drawn e^-1 as often at the same distance, whatever the
    model's scale (temperature → 0: σ_BRDF order; large: plain k-means++).  Where every
    remaining candidate lies on a pick (D = 0 for all), the rest go in σ_BRDF order.  Candidates
    with a σ_BRDF that is not finite come after the others, in code order.  The order depends on
    k only through where it stops: `rank` is `select` of all.
    """

    name, label, needs_embeddings = "sigma_brdf_kmeanspp", SIGMA, True

    def __init__(self, *, seed: int = 0, temperature: float = 1.0) -> None:
        super().__init__(seed=seed)
        if not (isinstance(temperature, (int, float)) and math.isfinite(temperature) and temperature > 0):
            raise UmatError(f"{self.name}: temperature {temperature!r} must be a number > 0")
        self.temperature = float(temperature)

    def select(self, table: Sequence[Candidate], k: int, *, measured: Mapping[str, int] | None = None,
               family_sizes: Mapping[str, int] | None = None) -> list[Pick]:
        check_k(table, k)
        check_codes(table, self.name)
        table = sorted(table, key=lambda c: c.code)  # the draws never depend on the row order
        sigma = column_values(table, "sigma_brdf")
        x, usable = embedding_matrix(table)
        why = _fallback(table, usable, self.name)
        if why is not None:
            picks = Strategy.rank(self, table)[:k]  # the base ranking by compute_score (σ_BRDF)
            return [Pick(p.code, p.family, p.rank, p.score, f"{p.reason}; {why}") for p in picks]
        finite = np.flatnonzero(np.isfinite(sigma))
        picks: list[Pick] = []
        if len(finite) and k:
            picks = self._draw(table, sigma, x, finite, k)
        for i in _by_sigma(table, np.flatnonzero(~np.isfinite(sigma)))[:k - len(picks)]:
            picks.append(Pick(table[i].code, table[i].family, len(picks) + 1, float(sigma[i]),
                              f"{_sigma_text(sigma[i])}: after the {len(finite)} scored candidates, by code"))
        return picks

    def compute_score(self, table: Sequence[Candidate]) -> np.ndarray:
        return column_values(table, "sigma_brdf")

    def _draw(self, table, sigma, x, finite, k) -> list[Pick]:
        """The k-means++ batch over the scored candidates (indices `finite`, in code order)."""
        s = float(sigma[finite].std()) if len(finite) > 1 else 0.0
        weight = np.exp((sigma[finite] - sigma[finite].max()) / (self.temperature * (s if s > 0 else 1.0)))
        points, rng = x[finite], np.random.default_rng(self.seed)
        by_sigma = [int(np.searchsorted(finite, i)) for i in _by_sigma(table, finite)]  # positions in `finite`
        taken = np.zeros(len(finite), dtype=bool)
        d2, nearest = np.full(len(finite), np.inf), np.zeros(len(finite), dtype=int)
        picks: list[Pick] = []
        while len(picks) < min(k, len(finite)):
            p = np.where(taken, 0.0, weight * d2) if picks else None
            total = float(p.sum()) if p is not None else 0.0
            if not picks:
                j = by_sigma[0]
                how = f"the highest of {len(finite)} scored: the first of the {SIGMA}-weighted k-means++ batch"
            elif total > 0 and math.isfinite(total):
                j = int(rng.choice(len(finite), p=p / total))
                how = (f"drawn {ordinal(len(picks) + 1)} by {SIGMA}-weighted k-means++ (seed {self.seed}): "
                       f"p = {num(p[j] / total)}, distance {num(math.sqrt(d2[j]))} to the nearest earlier pick, "
                       f"{table[finite[nearest[j]]].code}")
            else:
                j = next(m for m in by_sigma if not taken[m])
                how = f"{ordinal(len(picks) + 1)} in {SIGMA} order: every candidate left lies on an earlier pick"
            i = int(finite[j])
            picks.append(Pick(table[i].code, table[i].family, len(picks) + 1, float(sigma[i]),
                              f"{_sigma_text(sigma[i])}, {how}"))
            taken[j] = True
            dj = ((points - points[j]) ** 2).sum(axis=1)
            nearest, d2 = np.where(dj < d2, j, nearest), np.minimum(d2, dj)
        return picks

    def rank(self, table: Sequence[Candidate]) -> list[Pick]:
        return self.select(table, len(table))
