"""Measures of a predicted map stack against the truth (paper §6.2): pure functions on tensors.

Map stacks are (5,H,W) tensors in umat_al.maps.CHANNELS order (n_x, n_y, n_z, roughness, specular).

- `pearson`, `l1`, `angular_error_deg`: per-map accuracy (ρ and L1 for roughness and specular,
  the mean angle between normals in degrees).
- `l_brdf`: rendered perceptual accuracy, the paper's Eq. (3), with K a constant grey albedo
  (render.GREY_ALBEDO) and S = render.LIGHT_VIEW_PAIRS; f·cos θ_l uses cos θ_l = l_z.
- `table2`: the row of the paper's ablation table for one material, keys `umat_al.metric_names.TABLE2_KEYS`.
- `artifacts`: the artifact detector (homogeneity, its ratio to the scan's, inverse mutual
  information; a map has artifacts when 2 of its 3 measures exceed `ARTIFACT_THRESHOLDS`).
- `trivial_maps`, `stack_means`, `skill`: the trivial predictor (flat normals, the pool's mean
  roughness and specular everywhere) and a model's margin over it, 1 − metric/metric_trivial.
- `spearman`, `sparsification`, `topk_capture`, `sigma_brdf_quality`: how well an uncertainty
  ranks the error over materials (rank correlation, the sparsification curve and its area AUSE,
  the share of the k worst materials among the k most uncertain).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from umat_al.errors import BadMaps
from umat_al.maps import N_CHANNELS, SLICES
from umat_al.render import GREY_ALBEDO, LIGHT_VIEW_PAIRS, brdf_grey, light_cosine

#: (t1, t2, t3) per map, from the paper's text (§6.2).
ARTIFACT_THRESHOLDS = {"specular": (0.01, 1.41, 1.33), "roughness": (0.01, 0.99, 3.12)}
#: Box-filter side = BOX_PER_INCH · PPI pixels; PPI unknown -> DEFAULT_PPI (the paper's scans).
BOX_PER_INCH = 0.1275
DEFAULT_PPI = 1000.0
#: Bins per axis of the joint histogram behind the mutual information (each image min-max scaled).
MI_BINS = 32
#: H(scan) is floored here before H(M)/H(X): below ~1/10 of a 16-bit code value a scan's
#: inhomogeneity is rounding, not texture.  MI is floored at _MI_FLOOR before 1/MI.
H_FLOOR = 1e-6
_MI_FLOOR = 1e-12
#: The stacked layout's slices (umat_al.maps registry): the paper's metrics are about these three maps.
_NRM, _RGH, _SPC = SLICES["normals"], SLICES["roughness"], SLICES["specular"]
_LUMA = (0.2126, 0.7152, 0.0722)  # Rec. 709, the scan's grey for homogeneity and MI


def _flat(a: torch.Tensor, b: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    if a.shape != b.shape:
        raise BadMaps(f"cannot compare maps of shapes {tuple(a.shape)} and {tuple(b.shape)}")
    return a.detach().reshape(-1).double(), b.detach().reshape(-1).double()


def pearson(a: torch.Tensor, b: torch.Tensor) -> float:
    """Pearson ρ over all elements.  If either map is constant ρ is undefined: 1.0 when the maps
    are identical, else 0.0 (a constant prediction explains none of the truth's variation)."""
    x, y = _flat(a, b)
    x, y = x - x.mean(), y - y.mean()
    sx, sy = x.square().sum().sqrt(), y.square().sum().sqrt()
    if float(sx) == 0.0 or float(sy) == 0.0:
        return 1.0 if torch.equal(a, b) else 0.0
    return float((x * y).sum() / (sx * sy))


def l1(a: torch.Tensor, b: torch.Tensor) -> float:
    """Mean absolute difference."""
    x, y = _flat(a, b)
    return float((x - y).abs().mean())


def angular_error_deg(n_gt: torch.Tensor, n_pred: torch.Tensor) -> float:
    """Mean angle in degrees between normal maps (3,H,W) (each normalised first), via atan2(|a×b|, a·b)."""
    if n_gt.shape != n_pred.shape or n_gt.shape[0] != 3:
        raise BadMaps(f"normal maps must both be (3,H,W), got {tuple(n_gt.shape)} and {tuple(n_pred.shape)}")
    a, b = (F.normalize(t.detach().double(), dim=0, eps=1e-12) for t in (n_gt, n_pred))
    cross = torch.linalg.cross(a, b, dim=0).norm(dim=0)
    return float(torch.rad2deg(torch.atan2(cross, (a * b).sum(0))).mean())


def _stack(m: torch.Tensor, name: str) -> torch.Tensor:
    if m.ndim != 3 or m.shape[0] != N_CHANNELS:
        raise BadMaps(f"{name}: map stack has shape {tuple(m.shape)}, expected ({N_CHANNELS}, H, W)")
    m = m.detach().float().clone()
    m[_NRM] = F.normalize(m[_NRM], dim=0, eps=1e-12)
    return m


def l_brdf(gt: torch.Tensor, pred: torch.Tensor, *, pairs: torch.Tensor = LIGHT_VIEW_PAIRS,
           albedo: float = GREY_ALBEDO, rows_per_chunk: int | None = None) -> float:
    """Eq. (3): mean over pixels of sqrt( mean over S of cbrt( cos²θ_l (f(gt,K) − f(pred,K))² ) ).

    f is the full BRDF with grey albedo K (diffuse included: the n·l, n·v masks of the two stacks
    differ); the three colour channels are equal, so one is evaluated.  Normals are normalised
    first.  Evaluated in row chunks so temporaries stay (|S|, rows, W).
    """
    if gt.shape != pred.shape:
        raise BadMaps(f"l_brdf: ground truth {tuple(gt.shape)} and prediction {tuple(pred.shape)} differ in shape")
    g, p = _stack(gt, "ground truth"), _stack(pred, "prediction")
    light, view = pairs[:, 0].to(g), pairs[:, 1].to(g)
    cos2 = light_cosine(light).square()[:, None, None]
    height, width = g.shape[-2:]
    rows = rows_per_chunk or max(1, (1 << 21) // (len(pairs) * width))
    total = 0.0
    for top in range(0, height, rows):
        fg, fp = (brdf_grey(m[None, _NRM, top:top + rows], m[None, _RGH, top:top + rows],
                            m[None, _SPC, top:top + rows], light, view, albedo=albedo)[0] for m in (g, p))
        per_pixel = (cos2 * (fg - fp).square()).pow(1.0 / 3.0).mean(0).sqrt()
        total += float(per_pixel.double().sum())
    return total / (height * width)


def table2(gt: torch.Tensor, pred: torch.Tensor) -> dict[str, float]:
    """The paper's per-material accuracy metrics for (5,H,W) stacks, keys TABLE2_KEYS:
    rho_/l1_ specular and roughness, angular_deg (normals, degrees), l_brdf (Eq. 3)."""
    if gt.shape != pred.shape or gt.ndim != 3 or gt.shape[0] != N_CHANNELS:
        raise BadMaps(f"table2: need two ({N_CHANNELS},H,W) stacks of the same shape, got {tuple(gt.shape)} and {tuple(pred.shape)}")
    return {
        "spec_rho": pearson(gt[_SPC], pred[_SPC]),
        "rough_rho": pearson(gt[_RGH], pred[_RGH]),
        "angular_deg": angular_error_deg(gt[_NRM], pred[_NRM]),
        "spec_l1": l1(gt[_SPC], pred[_SPC]),
        "rough_l1": l1(gt[_RGH], pred[_RGH]),
        "l_brdf": l_brdf(gt, pred),
    }


# --- the artifact detector ---------------------------------------------------------------

def box_side(ppi: float | None) -> int:
    """The box filter's side in pixels for a scan's PPI (None: DEFAULT_PPI), before clamping."""
    return max(1, int(math.floor(BOX_PER_INCH * (DEFAULT_PPI if ppi is None else float(ppi)) + 0.5)))


def box_filter(image: torch.Tensor, side: int) -> torch.Tensor:
    """Mean over every side×side window of an (H,W) image, valid windows only: (H−side+1, W−side+1).
    Summed-area table in float64 of the mean-centred image (smaller sums, less cancellation), O(HW)
    for any side."""
    image = image.double()
    mean = image.mean()
    sat = F.pad((image - mean).cumsum(0).cumsum(1), (1, 0, 1, 0))
    s = side
    return (sat[s:, s:] - sat[:-s, s:] - sat[s:, :-s] + sat[:-s, :-s]) / (s * s) + mean


def homogeneity(image: torch.Tensor, side: int) -> float:
    """H(I): mean L1 difference between the box-filtered image and itself shifted by `side` pixels
    up, down, left and right, over the pixels where both exist (up/down and left/right then give
    the same differences, so H is the mean of the vertical and the horizontal term).  Needs
    side ≤ min(H, W) // 2."""
    b = box_filter(image, side)
    vertical = (b[side:] - b[:-side]).abs().mean()
    horizontal = (b[:, side:] - b[:, :-side]).abs().mean()
    return float((vertical + horizontal) / 2)


def mutual_information(a: torch.Tensor, b: torch.Tensor, *, bins: int = MI_BINS) -> float:
    """MI(a, b) in nats from a bins×bins joint histogram of two (H,W) images, each min-max scaled."""
    def quantise(t: torch.Tensor) -> torch.Tensor:
        t = t.reshape(-1).double()
        lo, hi = t.min(), t.max()
        span = (hi - lo).clamp_min(1e-300)
        return ((t - lo) / span * bins).long().clamp_(0, bins - 1)

    joint = torch.bincount(quantise(a) * bins + quantise(b), minlength=bins * bins).double().view(bins, bins)
    pxy = joint / joint.sum()
    px, py = pxy.sum(1, keepdim=True), pxy.sum(0, keepdim=True)
    nz = pxy > 0
    return float((pxy[nz] * (pxy[nz] / (px * py).expand_as(pxy)[nz]).log()).sum().clamp_min(0.0))


def _grey(scan: torch.Tensor) -> torch.Tensor:
    if scan.ndim == 2:
        scan = scan[None]
    if scan.ndim != 3 or scan.shape[0] not in (1, 3):
        raise BadMaps(f"scan must be (3,H,W), (1,H,W) or (H,W), got {tuple(scan.shape)}")
    if not scan.is_floating_point():
        scan = scan.double() / float(torch.iinfo(scan.dtype).max)
    scan = scan.detach().double()
    return scan[0] if scan.shape[0] == 1 else torch.einsum("chw,c->hw", scan, scan.new_tensor(_LUMA))


def artifacts(scan: torch.Tensor, pred: torch.Tensor, *, ppi: float | None = None) -> dict:
    """The artifact detector for one predicted stack (5,H,W) and its scan (3,H,W) (float in [0,1],
    or integer, scaled by its dtype's maximum; turned grey with Rec. 709 weights).

    Box side = round(0.1275 · PPI) px (PPI None: 1000).  On images smaller than twice that, the side
    is clamped to min(H, W) // 2 (the shifted comparison needs it) and `box_clamped` is True.

    Returns {"ppi", "box_side", "box_side_requested", "box_clamped", "h_scan",
    "roughness": {...}, "specular": {...}, "artifact": bool}, each map's entry holding
    e1 = H(M), e2 = H(M)/H(X), e3 = 1/MI(X, M), "exceeds" (three bools, e_i > t_i) and
    "artifact" (at least 2 of 3 exceed).  H(X) is floored at H_FLOOR and MI at 1e-12 before dividing.
    The thresholds were tuned on 1000-PPI scans with a 128-px box; on clamped boxes they are a guide.
    """
    grey = _grey(scan)
    if pred.ndim != 3 or pred.shape[0] != N_CHANNELS or pred.shape[-2:] != grey.shape:
        raise BadMaps(f"artifacts: prediction {tuple(pred.shape)} must be ({N_CHANNELS},H,W) with the scan's size "
                      f"{tuple(grey.shape)}")
    requested = box_side(ppi)
    side = max(1, min(requested, min(grey.shape) // 2))
    h_scan = homogeneity(grey, side)
    out: dict = {"ppi": DEFAULT_PPI if ppi is None else float(ppi), "box_side": side,
                 "box_side_requested": requested, "box_clamped": side != requested, "h_scan": h_scan}
    for name in ARTIFACT_THRESHOLDS:
        m = pred[SLICES[name]][0].detach().double()
        e1 = homogeneity(m, side)
        e = (e1, e1 / max(h_scan, H_FLOOR), 1.0 / max(mutual_information(grey, m), _MI_FLOOR))
        exceeds = [bool(v > t) for v, t in zip(e, ARTIFACT_THRESHOLDS[name])]
        out[name] = {"e1": e[0], "e2": e[1], "e3": e[2], "exceeds": exceeds, "artifact": sum(exceeds) >= 2}
    out["artifact"] = any(out[name]["artifact"] for name in ARTIFACT_THRESHOLDS)
    return out


# --- the trivial predictor ---------------------------------------------------------------

def trivial_maps(like: torch.Tensor, roughness: float, specular: float) -> torch.Tensor:
    """The trivial predictor's (5,H,W) stack, of the shape, float dtype and device of the stack
    `like`: flat normals (0, 0, 1), and `roughness` and `specular` everywhere."""
    if like.ndim != 3 or like.shape[0] != N_CHANNELS:
        raise BadMaps(f"trivial_maps: map stack has shape {tuple(like.shape)}, expected ({N_CHANNELS}, H, W)")
    out = torch.zeros(like.shape, dtype=like.dtype if like.is_floating_point() else torch.float32,
                      device=like.device)
    out[_NRM.stop - 1], out[_RGH], out[_SPC] = 1.0, roughness, specular
    return out


def stack_means(stacks: Iterable) -> tuple[float, float]:
    """(mean roughness, mean specular) over (5,H,W) stacks (arrays or tensors), each stack weighted
    equally whatever its size: the trivial predictor's constants for a pool."""
    means = []
    for m in stacks:
        if m.ndim != 3 or m.shape[0] != N_CHANNELS:
            raise BadMaps(f"stack_means: map stack has shape {tuple(m.shape)}, expected ({N_CHANNELS}, H, W)")
        means.append([float(np.asarray(m[sl], dtype=np.float64).mean()) for sl in (_RGH, _SPC)])
    if not means:
        raise BadMaps("stack_means: no map stacks to average (the trivial predictor needs measured materials)")
    roughness, specular = np.mean(means, axis=0)
    return float(roughness), float(specular)


def _finite(value) -> bool:
    return value is not None and not isinstance(value, bool) and math.isfinite(float(value))


def skill(metric: float | None, trivial: float | None) -> float | None:
    """1 − metric/trivial: 1 for a perfect model, 0 for one no better than the trivial predictor,
    negative for a worse one.  None when either is missing or non-finite, or `trivial` is 0."""
    if not (_finite(metric) and _finite(trivial)) or float(trivial) == 0.0:
        return None
    return 1.0 - float(metric) / float(trivial)


# --- how well an uncertainty ranks the error ---------------------------------------------

#: sigma_brdf_quality's scalar keys (Round.metrics["test"] and `umat-al evaluate` use these names).
QUALITY_KEYS = ("pearson_sigma_lbrdf", "spearman_sigma_lbrdf", "ause", "ause_random", "topk_capture", "topk_k")


def _vectors(a, b) -> tuple[np.ndarray, np.ndarray]:
    """Two equally long, non-empty, finite float64 vectors from sequences, arrays or tensors."""
    x, y = (np.asarray(v.detach().cpu() if isinstance(v, torch.Tensor) else v, dtype=np.float64).reshape(-1)
            for v in (a, b))
    if x.size != y.size or not x.size:
        raise ValueError(f"need two non-empty vectors of the same length, got {x.size} and {y.size} values")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        raise ValueError("values must be finite (leave out the items without a σ or an error)")
    return x, y


def ranks(x) -> np.ndarray:
    """1-based ranks of a vector's values; tied values get the mean of the ranks they span."""
    x = np.asarray(x, dtype=np.float64).reshape(-1)
    order = np.argsort(x, kind="stable")
    ordered = x[order]
    starts = np.flatnonzero(np.r_[True, ordered[1:] != ordered[:-1]])
    ends = np.r_[starts[1:], x.size]
    out = np.empty(x.size)
    out[order] = np.repeat((starts + ends + 1) / 2, ends - starts)
    return out


def spearman(a, b) -> float:
    """Spearman's rank correlation: Pearson ρ of the average ranks (ties share their mean rank)."""
    x, y = _vectors(a, b)
    return pearson(torch.from_numpy(ranks(x)), torch.from_numpy(ranks(y)))


def _tie_means(sigma: np.ndarray, err: np.ndarray) -> np.ndarray:
    """Each error replaced by the mean error of the items of equal σ: removing part of a tie
    group then removes its expected error under a random tie-break."""
    _, group = np.unique(sigma, return_inverse=True)
    return (np.bincount(group, weights=err) / np.bincount(group))[group]


def _remaining_means(ordered: np.ndarray, removed: np.ndarray) -> np.ndarray:
    """Mean of `ordered[k:]` for every k in `removed` (each k < len(ordered))."""
    tail = np.cumsum(ordered[::-1])[::-1]
    return tail[removed] / (ordered.size - removed)


def _area(y: np.ndarray, x: np.ndarray) -> float:
    """The trapezoid rule's integral of y over x."""
    return float(((y[1:] + y[:-1]) / 2 * np.diff(x)).sum())


def sparsification(sigma, err, *, steps: int = 20) -> dict:
    """The sparsification curve of an uncertainty `sigma` over n items with errors `err`: the
    mean error of the items left after removing the fraction f with the highest σ, at `steps`
    fractions from 0 to 1 − 1/n (⌊f·n⌋ items removed; one is left at the end).  Tied σ are
    removed in the expected order of a random tie-break.  The oracle curve removes by the error.

    Returns {"fraction", "sigma", "oracle"} (lists of floats), "ause" (the area between the σ and
    the oracle curves by trapezoids over the fractions: 0 when σ orders the errors perfectly)
    and "ause_random" (that area for a random ordering, whose expected curve is flat at the mean
    error): σ ranks the errors better than chance where ause < ause_random.
    """
    s, e = _vectors(sigma, err)
    if steps < 2:
        raise ValueError(f"sparsification: steps={steps}; need at least 2 fractions")
    n = e.size
    fraction = np.linspace(0.0, 1.0 - 1.0 / n, steps)
    removed = np.floor(fraction * n + 1e-9).astype(np.int64)
    by_sigma = _remaining_means(_tie_means(s, e)[np.argsort(-s, kind="stable")], removed)
    oracle = _remaining_means(np.sort(e)[::-1], removed)
    return {"fraction": fraction.tolist(), "sigma": by_sigma.tolist(), "oracle": oracle.tolist(),
            "ause": _area(by_sigma - oracle, fraction), "ause_random": _area(e.mean() - oracle, fraction)}


def topk_capture(sigma, err, k: int) -> float:
    """The share of the k items of largest error that are among the k of largest σ (ties broken
    by position: the earlier item ranks higher)."""
    s, e = _vectors(sigma, err)
    if not 1 <= k <= e.size:
        raise ValueError(f"topk_capture: k={k}, expected 1 <= k <= {e.size} (the number of items)")
    worst, flagged = (np.argsort(-v, kind="stable")[:k] for v in (e, s))
    return np.intersect1d(worst, flagged).size / k


def sigma_brdf_quality(rows: Sequence[Mapping], *, steps: int = 20) -> dict:
    """How well σ_BRDF tracks L_BRDF over materials: `rows` hold "sigma_brdf" and "l_brdf" (rows
    where either is missing or non-finite are left out).

    Returns QUALITY_KEYS: Pearson and Spearman of σ_BRDF against L_BRDF, the sparsification
    curve's AUSE and the random ordering's, the share of the k = max(1, round(n/4)) worst
    materials that the k highest σ_BRDF catch, and k; and "sparsification", the curves
    ({"fraction", "sigma", "oracle"}).  With fewer than 2 usable rows every value is None.
    """
    usable = [(r["sigma_brdf"], r["l_brdf"]) for r in rows
              if _finite(r.get("sigma_brdf")) and _finite(r.get("l_brdf"))]
    if len(usable) < 2:
        return {**dict.fromkeys(QUALITY_KEYS), "sparsification": None}
    sigma, err = np.array(usable, dtype=np.float64).T
    k = max(1, round(len(usable) / 4))
    curves = sparsification(sigma, err, steps=steps)
    return {"pearson_sigma_lbrdf": pearson(torch.from_numpy(sigma), torch.from_numpy(err)),
            "spearman_sigma_lbrdf": spearman(sigma, err), "ause": curves.pop("ause"),
            "ause_random": curves.pop("ause_random"), "topk_capture": topk_capture(sigma, err, k), "topk_k": k,
            "sparsification": curves}
