"""Round 0's pick, before any model exists: which materials a campaign measures first.

Two cold starts, each a `Strategy` with `uses_model = False` (a campaign's `cold_start` setting
chooses, `COLD_STARTS`):

- `ColdStart` ("stratified", the default): a seeded random pick stratified by family
  (`stratified_random`), counting the pool materials measured already.
- `TypiclustColdStart` ("typiclust"): TypiClust (Hacohen et al. 2022): the pool's embeddings in
  k clusters (a seeded k-means, k the batch), the most typical scan of each.

Pure: numpy only, no catalog, no torch.  The embeddings come with the candidates
(`Candidate.embedding`); where round 0 has no trained model, the pipeline fills them from an
untrained generator (`pipelines.evaluation.untrained_embeddings`, which says why).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence

import numpy as np

from umat_al.errors import UmatError
from umat_al.ranking import Candidate, Pick, Strategy, check_codes, check_k, embedding_matrix, num, ordinal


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


class ColdStart(Strategy):
    """A campaign's first pick, with no model yet: seeded random, stratified by family
    (`stratified_random`).  Not a campaign's strategy: round 0 uses it where too few pool
    materials are measured for the first budget."""

    name, label, uses_model = "cold_start", "cold start", False

    def select(self, table: Sequence[Candidate], k: int, *, measured: Mapping[str, int] | None = None,
               family_sizes: Mapping[str, int] | None = None) -> list[Pick]:
        check_k(table, k)
        check_codes(table, self.name)
        return stratified_random(table, k, seed=self.seed, have=measured, sizes=family_sizes)

    def rank(self, table: Sequence[Candidate]) -> list[Pick]:
        return self.select(table, len(table))


def sq_distances(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Squared Euclidean distances (len(a), len(b)) between the rows of `a` and of `b` (never < 0)."""
    return np.maximum((a * a).sum(axis=1)[:, None] - 2.0 * a @ b.T + (b * b).sum(axis=1)[None, :], 0.0)


def kmeans(x: np.ndarray, k: int, *, seed: int, iterations: int = 100) -> np.ndarray:
    """Cluster labels (N,) of the rows of `x` (N, D) into `k` clusters: k-means++ seeding, then
    Lloyd's iterations until no label changes (at most `iterations`).  A cluster left empty takes
    the point farthest from its own centre (while that point's cluster keeps another).  Seeded:
    the same rows, in the same order, give the same labels."""
    n = len(x)
    if not 1 <= k <= n:
        raise UmatError(f"k-means: cannot make {k} clusters of {n} points")
    rng = np.random.default_rng(seed)
    centres = np.empty((k, x.shape[1]))
    centres[0] = x[int(rng.integers(n))]
    d2 = sq_distances(x, centres[:1])[:, 0]
    for c in range(1, k):
        total = d2.sum()
        j = int(rng.choice(n, p=d2 / total)) if total > 0 else int(rng.integers(n))
        centres[c] = x[j]
        d2 = np.minimum(d2, sq_distances(x, centres[c:c + 1])[:, 0])
    labels = np.full(n, -1)
    for _ in range(iterations):
        dist = sq_distances(x, centres)
        new = dist.argmin(axis=1)
        own = dist[np.arange(n), new]
        for empty in np.setdiff1d(np.arange(k), new):
            sizes = np.bincount(new, minlength=k)
            movable = np.flatnonzero(sizes[new] > 1)
            if not len(movable):
                break
            far = movable[own[movable].argmax()]
            new[far], own[far] = empty, -1.0
        if np.array_equal(new, labels):
            break
        labels = new
        for c in range(k):
            members = labels == c
            if members.any():
                centres[c] = x[members].mean(axis=0)
    return labels


def typicality(x: np.ndarray, neighbours: int) -> tuple[np.ndarray, int]:
    """(typicality of each row of `x`, the neighbours used): 1 / the mean Euclidean distance to
    its K = min(`neighbours`, N − 1) nearest other rows (TypiClust's); inf for a row whose K
    nearest are all at distance 0, and 1 for the single row of a one-row `x` (K = 0)."""
    n = len(x)
    k = min(neighbours, n - 1)
    if k < 1:
        return np.ones(n), 0
    dist = np.sqrt(sq_distances(x, x))
    np.fill_diagonal(dist, np.inf)
    mean = np.sort(dist, axis=1)[:, :k].mean(axis=1)
    return np.divide(1.0, mean, out=np.full(n, np.inf), where=mean > 0), k


class TypiclustColdStart(Strategy):
    """TypiClust (Hacohen et al. 2022), round 0's typicality pick: the candidates' embeddings in k
    clusters by a seeded k-means (`kmeans`, k = the batch), and from each its most typical scan
    (`typicality`: 1 / mean Euclidean distance to its `neighbours` nearest within the cluster,
    TypiClust's K = 20; ties by code).  Clusters are taken largest first (ties by their pick's
    code), so a shorter batch keeps the densest regions of the pool.  The embeddings are used as
    they are: on a 42-scan synthetic library, z-scoring each dimension first moved the clusters'
    agreement with the families by at most 0.03 NMI and left the share of scans whose nearest
    neighbour is of their family as it was.

    Unlike TypiClust's |measured| + k clusters, the measured pool materials are not clustered
    (their embeddings are not in the table; at a cold start there are few by definition).
    Candidates without a usable embedding (none, or with NaN) make it fall back to the
    stratified random pick (`stratified_random`), each reason saying why.
    """

    name, label, uses_model, needs_embeddings = "cold_start_typiclust", "typicality", False, True

    def __init__(self, *, seed: int = 0, neighbours: int = 20) -> None:
        super().__init__(seed=seed)
        if not (isinstance(neighbours, int) and neighbours >= 1):
            raise UmatError(f"{self.name}: neighbours {neighbours!r} must be an integer >= 1")
        self.neighbours = neighbours

    def select(self, table: Sequence[Candidate], k: int, *, measured: Mapping[str, int] | None = None,
               family_sizes: Mapping[str, int] | None = None) -> list[Pick]:
        check_k(table, k)
        check_codes(table, self.name)
        table = sorted(table, key=lambda c: c.code)  # the clustering never depends on the row order
        x, usable = embedding_matrix(table)
        if k == 0:
            return []
        if not usable.all():
            bad = [c.code for c, ok in zip(table, usable) if not ok]
            why = (f"typicality cold start fell back: {len(bad)} of {len(table)} candidates have no usable "
                   f"embedding ({', '.join(bad[:3])}{', …' if len(bad) > 3 else ''})")
            return [Pick(p.code, p.family, p.rank, p.score, f"{p.reason}; {why}")
                    for p in stratified_random(table, k, seed=self.seed, have=measured, sizes=family_sizes)]
        labels = kmeans(x, k, seed=self.seed)
        chosen = []  # (cluster size, code, index, typicality, K)
        for cluster in range(k):
            members = np.flatnonzero(labels == cluster)
            typ, used = typicality(x[members], self.neighbours)
            best = min(range(len(members)), key=lambda m: (-typ[m], table[members[m]].code))
            chosen.append((len(members), table[members[best]].code, int(members[best]), float(typ[best]), used))
        chosen.sort(key=lambda t: (-t[0], t[1]))
        picks = []
        for rank, (size, code, i, typ, used) in enumerate(chosen, start=1):
            how = (f"typicality {num(typ)} = 1/mean distance to its {used} nearest" if used
                   else "its only scan")
            picks.append(Pick(code, table[i].family, rank, typ if np.isfinite(typ) else 0.0,
                              f"cold start: most typical of cluster {rank} of {k} ({size} scan"
                              f"{'s' if size > 1 else ''}, {how}), seeded k-means (seed {self.seed}) "
                              f"of the pool's embeddings"))
        return picks

    def rank(self, table: Sequence[Candidate]) -> list[Pick]:
        return self.select(table, len(table))


#: The cold starts a campaign may choose (its `cold_start` setting), by setting value.
COLD_STARTS: dict[str, type[Strategy]] = {"stratified": ColdStart, "typiclust": TypiclustColdStart}
