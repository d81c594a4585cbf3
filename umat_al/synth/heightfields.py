"""Procedural height fields of textile microstructure, one generator per family.

A `Relief` is a height field (H,W) in pixels of a 1000-PPI scan (1 px = 25.4 µm, heights in the
same unit) with, per pixel, which part of the construction lies on top (`part`: 0 face / warp /
grain / pile, 1 second set / weft / purl / crease / corduroy valley, 2 terry loops) and the
index of that yarn (`yarn`: warp or weft index, knit course, leather cell), so materials can
give each yarn its own colour, roughness and specular.

Everything is vectorised over pixels; the only loops run over a handful of neighbour offsets
or layers.  Each family draws its scale, rotation and yarn jitter from the `rng` it is given,
so two materials of one family differ.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

FAMILIES: dict[str, str] = {
    "crepe": "woven", "jacquard": "woven", "pile": "woven", "plain": "woven", "satin": "woven",
    "twill": "woven", "fleece": "knit", "french_terry": "knit", "interlock": "knit",
    "jersey": "knit", "milano": "knit", "pique": "knit", "rib": "knit", "leather": "leather",
}
_LUT = 97  # per-yarn tables repeat after this many yarns (prime, so stripes do not beat with it)


@dataclass(frozen=True)
class Relief:
    """height (H,W) float32 px; part (H,W) int8; yarn (H,W) int32 (see module docstring)."""

    height: np.ndarray
    part: np.ndarray
    yarn: np.ndarray


# ---------------------------------------------------------------------------------- helpers

def blur(a: np.ndarray, sigma: float | tuple[float, float]) -> np.ndarray:
    """Gaussian blur of a (H,W) array with wrap-around borders (FFT), sigma in px (rows, cols)."""
    sy, sx = (sigma, sigma) if np.isscalar(sigma) else sigma
    h, w = a.shape
    fy = np.fft.fftfreq(h)[:, None]
    fx = np.fft.rfftfreq(w)[None, :]
    gain = np.exp(-2.0 * np.pi**2 * ((sy * fy) ** 2 + (sx * fx) ** 2)).astype(np.float32)
    return np.fft.irfft2(np.fft.rfft2(a.astype(np.float32)) * gain, s=a.shape).astype(np.float32)


def noise(rng: np.random.Generator, shape: tuple[int, int], sigma) -> np.ndarray:
    """Smooth Gaussian noise of unit standard deviation and correlation length `sigma` px."""
    n = blur(rng.standard_normal(shape).astype(np.float32), sigma)
    return (n - n.mean()) / max(float(n.std()), 1e-8)


def frame(rng: np.random.Generator, shape: tuple[int, int], *, max_angle: float = 4.0):
    """Pixel coordinates (x right, y down) rotated by a seeded small angle and shifted."""
    h, w = shape
    theta = np.deg2rad(rng.uniform(-max_angle, max_angle))
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    x, y = x - w / 2, y - h / 2
    c, s = np.cos(theta), np.sin(theta)
    ox, oy = rng.uniform(0, 1000, size=2)
    return (c * x - s * y + ox).astype(np.float32), (s * x + c * y + oy).astype(np.float32)


def _lut(rng: np.random.Generator, spread: float, n: int = _LUT) -> np.ndarray:
    return (1.0 + spread * rng.standard_normal(n)).astype(np.float32)


def _cells(coord: np.ndarray, widths) -> tuple[np.ndarray, np.ndarray]:
    """Split a coordinate into cells of periodic widths: (global cell index, cell centre)."""
    widths = np.asarray(widths, dtype=np.float32)
    period, k = float(widths.sum()), len(widths)
    starts = np.concatenate([[0.0], np.cumsum(widths)[:-1]]).astype(np.float32)
    rep = np.floor(coord / period)
    local = coord - rep * period
    idx = np.clip(np.searchsorted(np.cumsum(widths), local, side="right"), 0, k - 1)
    g = rep.astype(np.int64) * k + idx
    return g, _centre(g, starts, widths, period)


def _centre(g: np.ndarray, starts: np.ndarray, widths: np.ndarray, period: float) -> np.ndarray:
    k = len(widths)
    return (np.floor_divide(g, k) * period + starts[g % k] + widths[g % k] / 2).astype(np.float32)


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _dome(r2: np.ndarray) -> np.ndarray:
    """Rounded yarn cross-section: 1 at the axis, 0 at the edge (r² = 1)."""
    return np.sqrt(np.clip(1.0 - r2, 0.0, None))


def jittered_points(x: np.ndarray, y: np.ndarray, cell, rng: np.random.Generator, *,
                    jitter: float = 0.9, stagger: bool = False):
    """Per pixel, Worley distances to the nearest two points of a jittered grid of `cell` px
    (one size or (width, height); `stagger` shifts odd rows by half a cell, a hexagonal
    lattice) -> (f1, f2, id of the nearest point, dx, dy from the pixel to it)."""
    cw, ch = (cell, cell) if np.isscalar(cell) else cell
    n = 64
    jx, jy = rng.uniform(-jitter / 2, jitter / 2, (2, n, n)).astype(np.float32) + 0.5
    cy = np.floor(y / ch).astype(np.int64)
    f1 = np.full(x.shape, np.inf, np.float32)  # squared distances until the end
    f2 = f1.copy()
    ids = np.zeros(x.shape, np.int64)
    ndx, ndy = np.zeros_like(x), np.zeros_like(y)
    for dj in (-1, 0, 1):
        gy = cy + dj
        shift = 0.5 * (gy % 2) if stagger else 0.0
        cx = np.floor(x / cw - shift).astype(np.int64)
        for di in (-1, 0, 1):
            gx = cx + di
            key = (gx % n) * n + gy % n
            dx = (gx + shift + jx.ravel()[key]) * cw - x
            dy = (gy + jy.ravel()[key]) * ch - y
            d = dx * dx + dy * dy
            closer = d < f1
            f2 = np.minimum(f2, np.maximum(f1, d))
            f1 = np.minimum(f1, d)
            ids = np.where(closer, (gx % 4096) * 4096 + gy % 4096, ids)
            ndx, ndy = np.where(closer, dx, ndx), np.where(closer, dy, ndy)
    f1, f2 = np.sqrt(f1), np.sqrt(f2)
    return f1, f2, ids, ndx, ndy


# ---------------------------------------------------------------------------------- wovens

def _weave(rng, shape, over: Callable[[np.ndarray, np.ndarray], np.ndarray], *, pitch: float,
           width: tuple[float, float] = (0.85, 0.85), crimp: float = 0.8, lift: float = 2.2,
           flat: float = 1.0, twist: float = 0.12, wobble: float = 0.06, x=None, y=None) -> Relief:
    """Warp (vertical, part 0) and weft (horizontal, part 1) yarns interlaced by `over(i, j)`
    (True: warp above weft at warp i, weft j); rounded cross-sections, crimp, per-yarn jitter."""
    if x is None:
        x, y = frame(rng, shape)
    pu, pv = pitch, pitch * rng.uniform(0.85, 1.15)
    u = x / pu + wobble * noise(rng, shape, 3 * pitch)
    v = y / pv + wobble * noise(rng, shape, 3 * pitch)
    slub = 1.0 + 0.08 * noise(rng, shape, 1.5 * pitch)
    fibre = noise(rng, shape, 0.7)
    layers = []
    for along, across, sign, w in ((v, u, 1.0, width[0]), (u, v, -1.0, width[1])):
        idx = np.floor(across).astype(np.int64)
        f = across - idx
        wid = _lut(rng, 0.06)[idx % _LUT] * w
        hgt = _lut(rng, 0.08)[idx % _LUT] * lift
        prof = _dome(((f - 0.5) / (wid / 2)) ** 2) ** flat
        a = along - 0.5
        j0 = np.floor(a).astype(np.int64)
        t = _smoothstep(a - j0)
        ij = (idx, j0) if sign > 0 else (j0, idx)
        ij1 = (idx, j0 + 1) if sign > 0 else (j0 + 1, idx)
        s0 = np.where(over(*ij), 1.0, -1.0) * sign
        s1 = np.where(over(*ij1), 1.0, -1.0) * sign
        und = s0 + (s1 - s0) * t
        tw = twist * np.sin(2 * np.pi * (f + 2.5 * along + idx * 0.37))
        z = (hgt * slub * prof * (1 + tw + 0.06 * fibre) + crimp * und).astype(np.float32)
        z = np.where(prof > 0, z, -np.inf)
        layers.append((z, idx))
    (zw, iw), (zf, jf) = layers
    floor_z = np.float32(-crimp - 0.3 * lift) + 0.1 * fibre
    top = np.maximum(np.maximum(zw, zf), floor_z)
    part = np.where(zw >= zf, 0, 1).astype(np.int8)
    yarn = np.where(part == 0, iw, jf).astype(np.int32)
    return Relief(top.astype(np.float32), part, yarn)


def _pattern(table: np.ndarray) -> Callable:
    t = np.asarray(table, dtype=bool)
    return lambda i, j: t[i % t.shape[0], j % t.shape[1]]


def plain(rng, shape) -> Relief:
    return _weave(rng, shape, _pattern([[1, 0], [0, 1]]), pitch=rng.uniform(7, 13),
                  crimp=rng.uniform(0.6, 1.1), lift=rng.uniform(1.6, 2.6))


def twill(rng, shape) -> Relief:
    up, down = [(2, 1), (3, 1), (2, 2)][rng.integers(3)]
    n, step = up + down, rng.choice([-1, 1])
    table = [[((j - step * i) % n) < up for j in range(n)] for i in range(n)]
    return _weave(rng, shape, _pattern(table), pitch=rng.uniform(6, 10),
                  crimp=rng.uniform(0.6, 1.0), lift=rng.uniform(1.8, 2.8), width=(0.95, 0.9))


def _satin_table(n: int, step: int) -> list[list[bool]]:
    return [[j != (i * step) % n for j in range(n)] for i in range(n)]


def satin(rng, shape) -> Relief:
    n, step = [(5, 2), (5, 3), (8, 3), (8, 5)][rng.integers(4)]
    return _weave(rng, shape, _pattern(_satin_table(n, step)), pitch=rng.uniform(4, 6.5),
                  crimp=rng.uniform(0.3, 0.6), lift=rng.uniform(1.0, 1.6), width=(1.0, 0.95),
                  flat=0.5, twist=0.03, wobble=0.03)


def crepe(rng, shape) -> Relief:
    n = int(rng.integers(6, 11))
    table = rng.random((n, n)) < 0.5
    x, y = frame(rng, shape)
    pitch = rng.uniform(6, 9)
    amp = rng.uniform(0.6, 1.4)
    x = x + amp * noise(rng, shape, 0.5 * pitch)  # high-twist yarns crinkle the structure
    y = y + amp * noise(rng, shape, 0.5 * pitch)
    r = _weave(rng, shape, _pattern(table), pitch=pitch, crimp=rng.uniform(0.5, 0.9),
               lift=rng.uniform(1.2, 2.0), twist=0.2, x=x, y=y)
    grain = rng.uniform(2.0, 3.5)
    pebble = np.abs(noise(rng, shape, grain)) + 0.6 * np.clip(noise(rng, shape, 2 * grain), 0, None)
    return Relief((r.height + rng.uniform(1.2, 2.0) * pebble).astype(np.float32), r.part, r.yarn)


def jacquard(rng, shape) -> Relief:
    x, y = frame(rng, shape)
    pitch = rng.uniform(4.5, 7)
    ni, nj = int(np.ceil(max(shape) * 1.5 / pitch)) + 8, int(np.ceil(max(shape) * 1.5 / (0.85 * pitch))) + 8
    i0, j0 = int(np.floor((x.min()) / pitch)) - 4, int(np.floor((y.min()) / (1.15 * pitch))) - 4
    kind = rng.integers(3)
    ii, jj = np.mgrid[0:ni, 0:nj]
    if kind == 0:  # organic figure (floral-like blobs)
        fig = noise(rng, (ni, nj), rng.uniform(3, 6)) > rng.uniform(-0.3, 0.5)
    else:
        period = int(rng.integers(18, 36))
        a, b = (ii % period) - period / 2, (jj % period) - period / 2
        fig = (np.abs(a) + np.abs(b) < period * 0.35) if kind == 1 else (a * a + b * b < (period * 0.3) ** 2)
    n, step = [(5, 2), (8, 3)][rng.integers(2)]
    satin_t = np.asarray(_satin_table(n, step))
    ground = ~np.asarray([[((j - i) % 3) < 2 for j in range(3)] for i in range(3)])  # weft-faced twill

    def over(i, j):
        figure = fig[np.clip(i - i0, 0, ni - 1), np.clip(j - j0, 0, nj - 1)]
        return np.where(figure, satin_t[i % n, j % n], ground[i % 3, j % 3])

    return _weave(rng, shape, over, pitch=pitch, crimp=rng.uniform(0.4, 0.8), lift=rng.uniform(1.2, 2.0),
                  width=(1.0, 0.95), flat=0.7, x=x, y=y)


def pile(rng, shape) -> Relief:
    x, y = frame(rng, shape)
    lay = rng.uniform(0.6, 1.8)  # pile lay: fibres lean along the rows
    tips = np.clip(noise(rng, shape, (lay, 0.6)), 0.0, None) * rng.uniform(0.8, 1.4)
    crush = noise(rng, shape, rng.uniform(10, 30)) * rng.uniform(0.4, 1.2)
    height = tips + crush + 0.3 * noise(rng, shape, 1.5)
    part = np.zeros(shape, np.int8)
    yarn = np.zeros(shape, np.int32)
    if rng.random() < 0.4:  # corduroy: rounded pile wales with cut valleys
        pitch = rng.uniform(25, 60)
        g = np.floor(x / pitch)
        f = x / pitch - g
        prof = _dome(((f - 0.5) / 0.45) ** 2)
        height = height * (0.4 + 0.6 * prof) + rng.uniform(3, 6) * prof
        part = np.where(prof < 0.3, 1, 0).astype(np.int8)
        yarn = g.astype(np.int32)
    return Relief(height.astype(np.float32), part, yarn)


# ---------------------------------------------------------------------------------- knits

def _knit(rng, shape, *, pitch: float, ratio: float, wales=((1.0, 0, 0.0),), courses=((1.0, 0.0),),
          leg_angle: float = 25.0, leg_width: float = 0.46, lift: float = 3.0, x=None, y=None):
    """Weft knit seen from the face: each knit stitch is two tilted rounded legs that meet towards
    the top of the image (the chevrons of a wale); purl stitches are horizontal bumps.  `wales`: (width, kind 0 knit / 1 purl,
    height offset) repeating across; `courses`: (height in course units, height offset)."""
    if x is None:
        x, y = frame(rng, shape)
    pw, pc = pitch, pitch * ratio
    u = x / pw + 0.05 * noise(rng, shape, 2 * pw)
    v = y / pc + 0.05 * noise(rng, shape, 2 * pw)
    ww = [w for w, _, _ in wales]
    kinds = np.asarray([k for _, k, _ in wales])
    woff = np.asarray([o for _, _, o in wales], np.float32)
    cw = [c for c, _ in courses]
    coff = np.asarray([o for _, o in courses], np.float32)
    gw, cu0 = _cells(u, ww)
    gc, cv0 = _cells(v, cw)
    side_u = np.where(u >= cu0, 1, -1)  # legs reach at most into the nearer neighbour: 2x2 stitches
    side_v = np.where(v >= cv0, 1, -1)
    w_arr, c_arr = np.asarray(ww, np.float32), np.asarray(cw, np.float32)
    w_st = np.concatenate([[0], np.cumsum(w_arr)[:-1]]).astype(np.float32)
    c_st = np.concatenate([[0], np.cumsum(c_arr)[:-1]]).astype(np.float32)
    thick = _lut(rng, 0.07)  # per-course yarn thickness (barré)
    jit = rng.normal(0.0, 0.04, (2, 61, 59)).astype(np.float32)
    phi = np.deg2rad(leg_angle)
    fibre = noise(rng, shape, 0.7)
    top = np.full(shape, -np.inf, np.float32)
    part = np.zeros(shape, np.int8)
    yarn = gc.astype(np.int32)  # where no stitch covers the pixel (the gaps), its own course
    purl = bool((kinds == 1).any())
    for di in (0, 1):
        for dj in (0, 1):
            a, b = gw + di * side_u, gc + dj * side_v
            wk = a % len(ww)
            cu = _centre(a, w_st, w_arr, float(w_arr.sum())) + jit[0, a % 61, b % 59]
            cv = _centre(b, c_st, c_arr, float(c_arr.sum())) + jit[1, a % 61, b % 59]
            dx, dy = (u - cu) * pw, (v - cv) * pc
            wid = w_arr[wk] * pw
            hgt = lift * thick[b % _LUT] + woff[wk] * lift + coff[b % len(cw)] * lift
            z = np.full(shape, -np.inf, np.float32)
            for side in (-1.0, 1.0):  # the two legs of the V
                lx = dx - side * 0.22 * wid
                along = side * lx * np.sin(phi) + dy * np.cos(phi)
                across = side * lx * np.cos(phi) - dy * np.sin(phi)
                al = along / (0.72 * pc * c_arr[b % len(cw)] + 1e-6)
                r2 = al**2 + (across / (leg_width * 0.5 * wid)) ** 2
                leg = np.where(r2 < 1, _dome(r2) * (1 - 0.35 * al**2) * hgt, -np.inf)
                z = np.maximum(z, leg)
            if purl:
                bump_r2 = (dx / (0.5 * wid)) ** 2 + (dy / (0.42 * pc)) ** 2
                bump = np.where(bump_r2 < 1, _dome(bump_r2) * hgt * 0.8, -np.inf)
                z = np.where(kinds[wk] == 1, bump, z)
            better = z > top
            top = np.where(better, z, top)
            part = np.where(better, kinds[wk], part).astype(np.int8)
            yarn = np.where(better, b, yarn).astype(np.int32)
    floor_z = float(np.min(woff) * lift) - 0.2 * lift
    top = np.maximum(top, floor_z) + 0.08 * lift * fibre
    return Relief(top.astype(np.float32), part, yarn)


def jersey(rng, shape) -> Relief:
    return _knit(rng, shape, pitch=rng.uniform(16, 26), ratio=rng.uniform(0.7, 0.85),
                 leg_angle=rng.uniform(20, 30), lift=rng.uniform(2.5, 4.0))


def interlock(rng, shape) -> Relief:
    d = -rng.uniform(0.15, 0.3)
    return _knit(rng, shape, pitch=rng.uniform(10, 15), ratio=rng.uniform(0.75, 0.9),
                 wales=((1.0, 0, 0.0), (1.0, 0, d)), leg_angle=rng.uniform(14, 22),
                 leg_width=0.55, lift=rng.uniform(1.6, 2.6))


def rib(rng, shape) -> Relief:
    k, p = [(1, 1), (2, 2), (2, 1), (3, 1)][rng.integers(4)]
    depth = -rng.uniform(0.6, 1.1)
    wales = tuple([(1.0, 0, 0.0)] * k + [(0.6, 1, depth)] * p)
    return _knit(rng, shape, pitch=rng.uniform(14, 22), ratio=rng.uniform(0.65, 0.8), wales=wales,
                 leg_angle=rng.uniform(18, 26), lift=rng.uniform(2.8, 4.0))


def milano(rng, shape) -> Relief:
    welt = rng.uniform(0.2, 0.45)
    courses = ((1.0, welt), (1.0, welt), (0.6, -0.5))
    return _knit(rng, shape, pitch=rng.uniform(11, 16), ratio=rng.uniform(0.6, 0.75), courses=courses,
                 leg_angle=rng.uniform(15, 24), leg_width=0.52, lift=rng.uniform(2.0, 3.0))


def pique(rng, shape) -> Relief:
    x, y = frame(rng, shape)
    pitch, ratio = rng.uniform(10, 15), rng.uniform(0.7, 0.85)
    r = _knit(rng, shape, pitch=pitch, ratio=ratio, lift=rng.uniform(1.4, 2.2), x=x, y=y)
    cell = (2 * pitch, int(rng.integers(2, 4)) * pitch * ratio)  # tuck cells: 2 wales x 2-3 courses
    f1, f2, _, _, _ = jittered_points(x, y, cell, rng, jitter=0.1, stagger=True)
    edge = f2 - f1  # 0 on the tuck lines between cells
    bump = 1.0 - np.exp(-edge / (0.12 * min(cell)))
    height = r.height * 0.6 + rng.uniform(2.0, 3.5) * bump
    part = np.where(bump < 0.4, 1, r.part).astype(np.int8)
    return Relief(height.astype(np.float32), part, r.yarn)


def fleece(rng, shape) -> Relief:
    r = jersey(rng, shape)
    fuzz = (0.6 * np.clip(noise(rng, shape, (rng.uniform(0.6, 1.5), 0.6)), 0, None)
            + 0.6 * np.clip(noise(rng, shape, (0.6, rng.uniform(0.6, 1.5))), 0, None)
            + rng.uniform(0.5, 1.2) * np.clip(noise(rng, shape, rng.uniform(3, 6)), 0, None)  # pills
            + 0.4 * noise(rng, shape, 10))
    height = r.height * rng.uniform(0.15, 0.35) + rng.uniform(1.5, 2.5) * fuzz
    return Relief(height.astype(np.float32), np.zeros(shape, np.int8), r.yarn)


def french_terry(rng, shape) -> Relief:
    x, y = frame(rng, shape)
    pitch, ratio = rng.uniform(13, 18), rng.uniform(0.7, 0.85)
    r = _knit(rng, shape, pitch=pitch, ratio=ratio, lift=rng.uniform(1.5, 2.2), x=x, y=y)
    cell = (pitch * rng.uniform(1.6, 2.4), 2 * pitch * ratio)  # a loop every 2 courses, staggered
    f1, _, ids, dx, dy = jittered_points(x, y, cell, rng, jitter=0.25, stagger=True)
    size = _lut(rng, 0.12)[ids % _LUT]
    rx, ry = 0.26 * cell[0] * size, 0.32 * cell[1] * size
    rho = np.sqrt((dx / rx) ** 2 + (dy / ry) ** 2)
    tube = (rho - 1.0) * np.minimum(rx, ry) / rng.uniform(1.8, 2.6)
    hang = _smoothstep((0.7 - dy / ry) / 0.9)  # loops hang as a U: fade the ring's top
    loop = _dome(tube**2) * rng.uniform(3.0, 4.5) * hang * (1 + 0.2 * np.sin(np.arctan2(dy, dx) + ids))
    on = loop > 0.05
    height = np.where(on, np.maximum(r.height * 0.5 + loop, r.height * 0.5), r.height * 0.5)
    part = np.where(on, 2, r.part).astype(np.int8)
    return Relief(height.astype(np.float32), part, r.yarn)


# ---------------------------------------------------------------------------------- leather

def leather(rng, shape) -> Relief:
    x, y = frame(rng, shape, max_angle=90.0)
    cell = rng.uniform(16, 40)
    warp = rng.uniform(0.06, 0.12) * cell
    xw, yw = x + warp * noise(rng, shape, cell), y + warp * noise(rng, shape, cell)
    stretch = rng.uniform(1.0, 1.3)
    f1, f2, ids, _, _ = jittered_points(xw * stretch, yw / stretch, cell, rng)
    edge = f2 - f1  # 0 on the creases between grain cells
    width = rng.uniform(1.0, 2.0)
    pebble = blur((1.0 - np.exp(-edge / (rng.uniform(0.15, 0.3) * cell))) * (1.0 - 0.5 * (f1 / cell) ** 2),
                  0.08 * cell)
    crease = np.exp(-(edge / width) ** 2)
    g1, g2, _, _, _ = jittered_points(xw + 0.37, yw, cell / 3.0, rng)
    fine = np.exp(-((g2 - g1) / (0.8 * width)) ** 2)
    pores = np.clip(noise(rng, shape, 0.8) - 2.2, 0, None)
    height = (rng.uniform(2.0, 3.5) * pebble - rng.uniform(0.5, 1.2) * crease - 0.4 * fine
              - 1.5 * pores + 0.8 * noise(rng, shape, 25))
    part = (crease > 0.5).astype(np.int8)
    return Relief(height.astype(np.float32), part, (ids % 1_000_003).astype(np.int32))



GENERATORS: dict[str, Callable[[np.random.Generator, tuple[int, int]], Relief]] = {
    "crepe": crepe, "jacquard": jacquard, "pile": pile, "plain": plain, "satin": satin, "twill": twill,
    "fleece": fleece, "french_terry": french_terry, "interlock": interlock, "jersey": jersey,
    "milano": milano, "pique": pique, "rib": rib, "leather": leather,
}
assert set(GENERATORS) == set(FAMILIES)


def relief(family: str, rng: np.random.Generator, shape: tuple[int, int]) -> Relief:
    """The height field of one material of `family` (a key of FAMILIES)."""
    return GENERATORS[family](rng, shape)
