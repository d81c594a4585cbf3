"""A library's mix: which family each of its n materials is, and which of them are hard.

`balanced`: material i is of family list(FAMILIES)[i % 14] (round-robin) and only the
`ood_fraction` asked for gets sequins.  Every family is equally common, the case where picking
swatches at random is hardest to beat.

`lab`: unequal, like a lab's archive.  A few everyday families make up half of it, a tail of
families has a handful of materials each, and some materials are hard: sequined
(LAB_OOD_FRACTION) and glossy satins (LAB_GLOSSY_SATIN_FRACTION of the satins).  The
family counts depend on n alone (`family_counts`); the seed shuffles which index gets which
family, and picks the hard ones.
"""

from __future__ import annotations

import numpy as np

from umat_al.synth.heightfields import FAMILIES

MIXES: tuple[str, ...] = ("balanced", "lab")

#: Materials per family in a lab-mix library of LAB_REFERENCE_N materials (most common first).
#: A lab's archive is not balanced. Everyday apparel cloth (jersey, plain, twill, interlock)
#: makes up half of it (140 of 280). Satin, rib, pique and French terry come next (24-28
#: each). Six families the lab rarely sees have 6 each: at 280 that is one test material
#: apiece under the catalog's ~10 % split (round(0.6) = 1), with the other five in the pool.
#: Random picks follow this skew and mostly land on the common families. Picks by uncertainty
#: can go to the tail and to the hard materials, which is where they might beat random.
LAB_FAMILY_COUNTS: dict[str, int] = {
    "jersey": 44, "plain": 36, "twill": 31, "interlock": 29,
    "satin": 28, "rib": 27, "pique": 25, "french_terry": 24,
    "crepe": 6, "fleece": 6, "jacquard": 6, "milano": 6, "pile": 6, "leather": 6,
}
LAB_REFERENCE_N = 280
assert set(LAB_FAMILY_COUNTS) == set(FAMILIES) and sum(LAB_FAMILY_COUNTS.values()) == LAB_REFERENCE_N

#: The fewest materials of any family in a lab-mix library, so that no family is a singleton
#: (small n). A family this small has no test material: catalog.splits takes round(0.1 n), half
#: to even, which is 0 up to n = 5, and data.holdout_split takes 0 up to n = 4 and always keeps
#: one in the pool. So every family stays in the pool. A lab mix needs n >= 2 * 14 = LAB_MIN_N.
MIN_PER_FAMILY = 2
LAB_MIN_N = MIN_PER_FAMILY * len(FAMILIES)

#: Share of a lab-mix library with sequins sewn on (--ood-fraction's default under --mix lab).
#: These are the out-of-distribution swatches of an archive (embellished, metallic, mirror-like),
#: 14 of 280.
LAB_OOD_FRACTION = 0.05

#: Share of a lab-mix library's satins (those without sequins) that are glossy
#: (materials.GLOSSY_SATIN). Their roughness is below every family's usual range
#: (materials.LOOKS) and their specular at the top of them all: a high-gloss finish the archive
#: holds a few of, 9 of the 28 satins at 280.
LAB_GLOSSY_SATIN_FRACTION = 1 / 3


def check_mix(mix: str, n: int) -> None:
    """Raise ValueError, saying what to change, if `mix` is unknown or cannot hold n materials."""
    if mix not in MIXES:
        raise ValueError(f"unknown mix {mix!r}; choose one of {', '.join(MIXES)}")
    if mix == "lab" and n < LAB_MIN_N:
        raise ValueError(f"the lab mix needs at least {LAB_MIN_N} materials ({MIN_PER_FAMILY} per family), "
                         f"got n={n}; pass a larger n, or use the balanced mix")


def default_ood_fraction(mix: str) -> float:
    """The share of sequined materials when none is asked for: 0 (balanced) or LAB_OOD_FRACTION (lab)."""
    return LAB_OOD_FRACTION if mix == "lab" else 0.0


def family_counts(n: int, mix: str = "balanced") -> dict[str, int]:
    """Materials per family (FAMILIES order) in a library of n materials of `mix`.

    Lab: MIN_PER_FAMILY each, then the other n - LAB_MIN_N shared in proportion to
    LAB_FAMILY_COUNTS minus that floor. The largest-remainder method is used, and ties go to
    the more common family, so n = LAB_REFERENCE_N gives LAB_FAMILY_COUNTS exactly."""
    check_mix(mix, n)
    if mix == "balanced":
        return {f: n // len(FAMILIES) + (k < n % len(FAMILIES)) for k, f in enumerate(FAMILIES)}
    weights = {f: c - MIN_PER_FAMILY for f, c in LAB_FAMILY_COUNTS.items()}
    total, spare = sum(weights.values()), n - LAB_MIN_N
    quotas = {f: divmod(spare * w, total) for f, w in weights.items()}  # exact: (whole, remainder)
    left = spare - sum(whole for whole, _ in quotas.values())
    by_remainder = sorted(weights, key=lambda f: -quotas[f][1])  # stable: table order breaks ties
    counts = {f: MIN_PER_FAMILY + quotas[f][0] + (f in by_remainder[:left]) for f in weights}
    return {f: counts[f] for f in FAMILIES}


def family_order(n: int, *, mix: str = "balanced", seed: int = 0) -> list[str]:
    """The family of each material index 0..n-1: round-robin (balanced) or seeded shuffle (lab)."""
    counts = family_counts(n, mix)
    if mix == "balanced":
        families = list(FAMILIES)
        return [families[i % len(families)] for i in range(n)]
    pooled = [f for f, c in counts.items() for _ in range(c)]
    order = np.random.default_rng([int(seed), 11]).permutation(n)
    return [pooled[int(k)] for k in order]


def glossy_indices(families: list[str], ood: set[int], *, mix: str = "balanced", seed: int = 0) -> list[int]:
    """Which materials are glossy satins: none (balanced); in the lab mix, a seeded
    round(LAB_GLOSSY_SATIN_FRACTION * satins) of the satins that have no sequins."""
    if mix != "lab":
        return []
    satins = [i for i, f in enumerate(families) if f == "satin" and i not in ood]
    k = min(int(round(families.count("satin") * LAB_GLOSSY_SATIN_FRACTION)), len(satins))
    return sorted(int(i) for i in np.random.default_rng([int(seed), 13]).choice(satins, size=k, replace=False))
