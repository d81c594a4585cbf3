"""One synthetic textile: height field -> albedo, SVBRDF maps and its simulated flatbed scan.

Roughness and specular follow the construction (per part and per yarn, with family-typical
ranges: satins glossy, fleece and pile rough and dull, leather in between), but each material's
specular LEVEL is drawn independently of everything the scan shows; only the scan's weak
specular leak reveals it, so a model cannot fully infer it (`SynthMaterial.specular_level`).
`ood=True` sews metallic sequins on top: flat discs, very low roughness, high specular.
`glossy=True` (satins only) gives a high-gloss finish (GLOSSY_SATIN): the same weave and dye,
roughness below every family's usual range, specular at the top of them all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from umat_al.errors import UnknownFamily
from umat_al.maps import MapStack
from umat_al.synth.flatbed import simulate_scan
from umat_al.synth.heightfields import FAMILIES, Relief, blur, jittered_points, noise, relief


@dataclass(frozen=True)
class Look:
    """Family-typical ranges: roughness and specular levels, then per-part offset / factor."""

    rough: tuple[float, float]
    spec: tuple[float, float]
    part_rough: tuple[float, float, float] = (0.0, 0.05, 0.05)
    part_spec: tuple[float, float, float] = (1.0, 0.85, 0.8)
    fuzz: float = 0.02  # fibre-scale roughness noise


LOOKS: dict[str, Look] = {
    "satin": Look((0.15, 0.35), (0.55, 0.95), (0.0, 0.2, 0.0), (1.0, 0.5, 1.0)),
    "jacquard": Look((0.25, 0.45), (0.45, 0.85), (0.0, 0.25, 0.0), (1.0, 0.55, 1.0)),
    "plain": Look((0.5, 0.75), (0.2, 0.5)),
    "twill": Look((0.45, 0.7), (0.25, 0.55)),
    "crepe": Look((0.6, 0.85), (0.12, 0.4)),
    "pile": Look((0.78, 0.95), (0.05, 0.28), (0.0, 0.05, 0.0), (1.0, 0.7, 1.0), fuzz=0.05),
    "fleece": Look((0.82, 0.97), (0.03, 0.2), fuzz=0.05),
    "french_terry": Look((0.6, 0.85), (0.1, 0.35), (0.0, 0.05, 0.08), (1.0, 0.9, 0.7), fuzz=0.04),
    "interlock": Look((0.45, 0.7), (0.2, 0.5)),
    "jersey": Look((0.5, 0.75), (0.2, 0.45)),
    "milano": Look((0.45, 0.7), (0.25, 0.5)),
    "pique": Look((0.55, 0.8), (0.15, 0.4), (0.0, 0.1, 0.0), (1.0, 0.7, 1.0)),
    "rib": Look((0.5, 0.75), (0.2, 0.45), (0.0, 0.1, 0.0), (1.0, 0.7, 1.0)),
    "leather": Look((0.4, 0.7), (0.25, 0.6), (0.0, 0.15, 0.0), (1.0, 0.6, 1.0)),
}
assert set(LOOKS) == set(FAMILIES)

#: A satin finished to a high gloss (a charmeuse, a calendered or coated satin). Its roughness
#: (0.03-0.08) is below that of every family in LOOKS and its specular level (0.95-1.0) at the
#: top of all of them, so a model that has seen only ordinary satins gets it wrong: a hard
#: material of the lab mix.
GLOSSY_SATIN = Look((0.03, 0.08), (0.95, 1.0), (0.0, 0.05, 0.0), (1.0, 0.6, 1.0), fuzz=0.01)


@dataclass(frozen=True, eq=False)
class SynthMaterial:
    """albedo (3,H,W) and scan (3,H,W) float32 linear in [0,1]; height (H,W) px; maps (MapStack).

    specular_level: the per-material level the specular map was drawn around (the partly hidden
    truth); ood: whether sequins were added; glossy: whether it has the GLOSSY_SATIN finish."""

    family: str
    albedo: np.ndarray
    maps: MapStack
    scan: np.ndarray
    height: np.ndarray
    specular_level: float
    ood: bool = False
    glossy: bool = False


def normals_from_height(height: np.ndarray) -> np.ndarray:
    """Unit tangent-space normals (3,H,W) of a height field in px, by central differences.

    OpenGL convention: +X right, +Y UP the image (row 0 is the top), so n_y = +dh/drow."""
    h = height.astype(np.float32)
    d_row, d_col = np.gradient(h)
    n = np.stack([-d_col, d_row, np.ones_like(h)])
    return (n / np.sqrt((n**2).sum(axis=0, keepdims=True))).astype(np.float32)


# ---------------------------------------------------------------------------------- albedo

def _colour(rng: np.random.Generator, *, value=(0.2, 0.92), sat=(0.0, 0.8)) -> np.ndarray:
    """A dye colour as linear RGB (HSV drawn in display space, then decoded)."""
    h, s, v = rng.uniform(0, 1), rng.uniform(*sat) * rng.uniform(0.3, 1.0), rng.uniform(*value)
    k = (np.array([5.0, 3.0, 1.0]) + h * 6) % 6
    rgb = v - v * s * np.clip(np.minimum(k, 4 - k), 0, 1)
    return (rgb**2.2).astype(np.float32)


def _sequence(rng: np.random.Generator, palette: np.ndarray) -> np.ndarray:
    """A stripe repeat: yarn index -> palette index, as a table of 8-60 yarns."""
    widths = rng.integers(2, 16, size=rng.integers(2, 6))
    ids = np.concatenate([np.full(w, rng.integers(len(palette))) for w in widths])
    ids[: widths[0]] = 0
    return ids


def _print_mask(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    y, x = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float32)
    kind = rng.integers(3)
    if kind == 0:  # polka dots
        cell = rng.uniform(20, 60)
        f1, *_ = jittered_points(x, y, cell, rng, jitter=0.1, stagger=True)
        return np.clip((rng.uniform(0.2, 0.35) * cell - f1) / 1.5, 0, 1)
    if kind == 1:  # organic floral blobs
        return np.clip((noise(rng, shape, rng.uniform(6, 14)) - rng.uniform(0.3, 1.0)) * 3, 0, 1)
    period = rng.uniform(24, 80)  # geometric checks
    return ((np.sin(2 * np.pi * x / period) * np.sin(2 * np.pi * y / period)) > 0).astype(np.float32)


def _albedo(rng: np.random.Generator, family: str, r: Relief) -> np.ndarray:
    shape = r.height.shape
    group = FAMILIES[family]
    if family == "leather":
        base = _colour(rng, value=(0.08, 0.7), sat=(0.2, 0.8))
        mottle = 1 + 0.08 * noise(rng, shape, 20) + 0.03 * noise(rng, shape, 2)
        alb = base[:, None, None] * mottle * np.where(r.part == 1, 0.75, 1.0)
        return np.clip(alb, 0.005, 0.95).astype(np.float32)
    palette = np.stack([_colour(rng) for _ in range(4)])
    if rng.random() < 0.5:  # second yarn set: a shade of the first, or a contrast
        palette[1] = palette[0] * rng.uniform(0.7, 1.1)
    scheme = rng.choice(["solid", "stripes", "plaid", "print", "melange"], p=[0.35, 0.2, 0.15, 0.15, 0.15])
    if scheme == "plaid" and group != "woven":
        scheme = "stripes"
    seqs = [np.zeros(1, np.int64), np.ones(1, np.int64), np.full(1, 2)]  # per part: warp, weft, loops
    if scheme in ("stripes", "plaid"):
        seqs[0] = _sequence(rng, palette)
    if scheme == "plaid":
        seqs[1] = seqs[0]
    if group == "knit" or family == "pile":  # knits: one yarn per course; pile: one pile yarn
        seqs[1] = seqs[0]
    alb = np.zeros((3, *shape), np.float32)
    for p, seq in enumerate(seqs):
        on = r.part == p
        alb += palette[seq[r.yarn % len(seq)]].transpose(2, 0, 1) * on
    if scheme == "melange":  # heather: a quarter of the fibres lighter or darker than the rest
        fib = np.clip((noise(rng, shape, 0.6) - 0.65) * 2.5, 0, 1)[None]
        other = 0.65 * alb + 0.35 * np.float32(rng.choice([0.03, 0.6]))
        alb = alb * (1 - fib) + other * fib
    jit = (1 + 0.05 * rng.standard_normal(101)).astype(np.float32)
    alb *= jit[r.yarn % 101] * (1 + 0.04 * noise(rng, shape, 0.8))
    if scheme == "print":
        m = _print_mask(rng, shape) * rng.uniform(0.85, 1.0)
        ink = _colour(rng)
        alb = alb * (1 - m) + ink[:, None, None] * m * (1 + 0.03 * noise(rng, shape, 1.0))
    return np.clip(alb, 0.005, 0.95).astype(np.float32)


# ---------------------------------------------------------------------------------- maps

def _crown(height: np.ndarray) -> np.ndarray:
    """1 on yarn tops, 0 in the gaps between them (local height, normalised)."""
    local = height - blur(height, 4.0)
    return np.clip(0.5 + local / (2.5 * float(local.std()) + 1e-6), 0, 1)


def _rough_spec(rng: np.random.Generator, family: str, look: Look, r: Relief, specular_level: float):
    shape = r.height.shape
    crown = _crown(r.height)
    yj = rng.standard_normal((2, 101)).astype(np.float32)
    level = rng.uniform(*look.rough)
    rough = (level + np.asarray(look.part_rough, np.float32)[r.part] + 0.04 * yj[0][r.yarn % 101]
             + 0.08 * (1 - crown) + look.fuzz * noise(rng, shape, 0.8))
    spec = (specular_level * np.asarray(look.part_spec, np.float32)[r.part]
            * (1 + 0.12 * yj[1][r.yarn % 101]) * (0.7 + 0.3 * crown) * (1 + 0.08 * noise(rng, shape, 1.0)))
    if family == "leather":  # uneven finish across the hide
        rough = rough + 0.06 * noise(rng, shape, 30)
        spec = spec * (1 + 0.15 * noise(rng, shape, 30))
    return np.clip(rough, 0.02, 1.0).astype(np.float32), np.clip(spec, 0.0, 1.0).astype(np.float32)


def _sequins(rng: np.random.Generator, height, albedo, rough, spec):
    """Metallic sequins: flat raised discs, mirror-like, bright.  Returns the changed arrays."""
    shape = height.shape
    y, x = np.mgrid[0 : shape[0], 0 : shape[1]].astype(np.float32)
    radius = rng.uniform(7, 13)
    f1, _, ids, _, _ = jittered_points(x, y, 2.6 * radius, rng, jitter=0.3, stagger=True)
    present = rng.random(65521) < rng.uniform(0.35, 0.8)  # which lattice sites carry a sequin
    disc = (f1 < radius) & present[ids % len(present)]
    metal = np.array([[0.9, 0.9, 0.92], [0.95, 0.75, 0.35], _colour(rng, value=(0.7, 0.95))][rng.integers(3)])
    top = np.float32(np.percentile(height, 99.5) + rng.uniform(0.5, 1.0))
    height = np.where(disc, top, height).astype(np.float32)
    albedo = np.where(disc, metal.astype(np.float32)[:, None, None], albedo).astype(np.float32)
    rough = np.where(disc, np.float32(rng.uniform(0.02, 0.08)), rough).astype(np.float32)
    spec = np.where(disc, np.float32(rng.uniform(0.9, 1.0)), spec).astype(np.float32)
    return height, albedo, rough, spec


def generate_material(family: str, *, size: int = 256, seed: int = 0, ood: bool = False,
                      glossy: bool = False) -> SynthMaterial:
    """A seeded synthetic material of `family` (a key of FAMILIES), size x size px at 1000 PPI.

    `ood`: sequins on top; `glossy`: the GLOSSY_SATIN finish (satin only). Either way the
    weave, dye and scan noise are those of the same seed without it."""
    if family not in FAMILIES:
        raise UnknownFamily(f"unknown family {family!r}; choose one of {', '.join(FAMILIES)}")
    if glossy and family != "satin":
        raise ValueError(f"glossy is a satin finish; got family {family!r}")
    if int(size) < 8:
        raise ValueError(f"size must be at least 8 px, got {size}")
    if int(seed) < 0:
        raise ValueError(f"seed must be >= 0, got {seed}")
    fam_index = list(FAMILIES).index(family)
    base, extra, sensor = (np.random.default_rng(s)
                           for s in np.random.SeedSequence([int(seed), fam_index]).spawn(3))
    shape = (int(size), int(size))
    r = relief(family, base, shape)
    albedo = _albedo(base, family, r)
    look = GLOSSY_SATIN if glossy else LOOKS[family]  # the same draws either way, from other ranges
    specular_level = float(base.uniform(*look.spec))  # hidden: nothing above depends on it
    rough, spec = _rough_spec(base, family, look, r, specular_level)
    height = r.height
    if ood:
        height, albedo, rough, spec = _sequins(extra, height, albedo, rough, spec)
    maps = MapStack(normals_from_height(height), rough[None], spec[None]).validate(f"synthetic {family}")
    scan = simulate_scan(albedo, maps, height, rng=sensor)
    return SynthMaterial(family, albedo, maps, scan, height, specular_level, ood, glossy)
