"""Measures of a predicted map stack against the truth (paper §6.2): pure functions on tensors.

Map stacks are (5,H,W) tensors in umat_al.maps.CHANNELS order (n_x, n_y, n_z, roughness, specular).

- `pearson`, `l1`, `angular_error_deg`: per-map accuracy (ρ and L1 for roughness and specular,
  the mean angle between normals in degrees).
- `l_brdf`: rendered perceptual accuracy, the paper's Eq. (3), with K a constant grey albedo
  (render.GREY_ALBEDO) and S = render.LIGHT_VIEW_PAIRS; f·cos θ_l uses cos θ_l = l_z.
- `table2`: the row of the paper's ablation table for one material, keys `TABLE2_KEYS`.
- `artifacts`: the artifact detector (homogeneity, its ratio to the scan's, inverse mutual
  information; a map has artifacts when 2 of its 3 measures exceed `ARTIFACT_THRESHOLDS`).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from umat_al.errors import BadMaps
from umat_al.render import GREY_ALBEDO, LIGHT_VIEW_PAIRS, brdf_grey, light_cosine

#: table2's keys, in the paper's column order (ρ^S, ρ^R, L∠, L1^S, L1^R, L_BRDF).
TABLE2_KEYS = ("rho_specular", "rho_roughness", "angular_deg", "l1_specular", "l1_roughness", "l_brdf")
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
_CHANNEL = {"roughness": 3, "specular": 4}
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
    if m.ndim != 3 or m.shape[0] != 5:
        raise BadMaps(f"{name}: map stack has shape {tuple(m.shape)}, expected (5, H, W)")
    m = m.detach().float()
    return torch.cat([F.normalize(m[:3], dim=0, eps=1e-12), m[3:]], dim=0)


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
        fg, fp = (brdf_grey(m[None, :3, top:top + rows], m[None, 3:4, top:top + rows], m[None, 4:5, top:top + rows],
                            light, view, albedo=albedo)[0] for m in (g, p))
        per_pixel = (cos2 * (fg - fp).square()).pow(1.0 / 3.0).mean(0).sqrt()
        total += float(per_pixel.double().sum())
    return total / (height * width)


def table2(gt: torch.Tensor, pred: torch.Tensor) -> dict[str, float]:
    """The paper's per-material accuracy metrics for (5,H,W) stacks, keys TABLE2_KEYS:
    rho_/l1_ specular and roughness, angular_deg (normals, degrees), l_brdf (Eq. 3)."""
    if gt.shape != pred.shape or gt.ndim != 3 or gt.shape[0] != 5:
        raise BadMaps(f"table2: need two (5,H,W) stacks of the same shape, got {tuple(gt.shape)} and {tuple(pred.shape)}")
    return {
        "rho_specular": pearson(gt[4], pred[4]),
        "rho_roughness": pearson(gt[3], pred[3]),
        "angular_deg": angular_error_deg(gt[:3], pred[:3]),
        "l1_specular": l1(gt[4], pred[4]),
        "l1_roughness": l1(gt[3], pred[3]),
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
    if pred.ndim != 3 or pred.shape[0] != 5 or pred.shape[-2:] != grey.shape:
        raise BadMaps(f"artifacts: prediction {tuple(pred.shape)} must be (5,H,W) with the scan's size "
                      f"{tuple(grey.shape)}")
    requested = box_side(ppi)
    side = max(1, min(requested, min(grey.shape) // 2))
    h_scan = homogeneity(grey, side)
    out: dict = {"ppi": DEFAULT_PPI if ppi is None else float(ppi), "box_side": side,
                 "box_side_requested": requested, "box_clamped": side != requested, "h_scan": h_scan}
    for name, channel in _CHANNEL.items():
        m = pred[channel].detach().double()
        e1 = homogeneity(m, side)
        e = (e1, e1 / max(h_scan, H_FLOOR), 1.0 / max(mutual_information(grey, m), _MI_FLOOR))
        exceeds = [bool(v > t) for v, t in zip(e, ARTIFACT_THRESHOLDS[name])]
        out[name] = {"e1": e[0], "e2": e[1], "e3": e[2], "exceeds": exceeds, "artifact": sum(exceeds) >= 2}
    out["artifact"] = any(out[name]["artifact"] for name in _CHANNEL)
    return out
