"""Data augmentation of a scan and its maps together (the paper's §3.3).

Shapes: scan (3,H,W) or (B,3,H,W), linear RGB in [0,1]; maps (5,H,W) or (B,5,H,W) in
umat_al.maps.CHANNELS order.  Image convention: column index = +x (right), row 0 is the top
of the image and normals are OpenGL tangent space (+Y up the image), so

- a left-right flip negates n_x, an upside-down flip negates n_y;
- turning the picture counter-clockwise (as displayed) by θ turns every normal's (x, y) by +θ.

Geometric ops (crop, rescale, rotation, flips) move scan and maps together; roughness and
specular are only resampled, normals are also rotated and renormalised after interpolation.
Photometric ops (HSV jitter, noise, blur, random erasing) touch the scan only.  All
randomness comes from the `generator` argument (a torch.Generator), so a seed gives the same
output.  `Augment(AugmentConfig(...))(scan, maps, generator=g)` is the whole pipeline.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace

import torch
import torch.nn.functional as F

from umat_al.errors import UmatError
from umat_al.maps import SLICES

Pair = tuple[torch.Tensor, torch.Tensor]


# --- geometric ops: (scan, maps) -> (scan, maps), batched or not -------------------------------

_NRM = SLICES["normals"]
_NX, _NY = _NRM.start, _NRM.start + 1  # the normal's x (right) and y (up the image) components


def _turn_normals(maps: torch.Tensor, cos: float, sin: float) -> torch.Tensor:
    """Rotate the (n_x, n_y) of every normal by the angle with this cos/sin."""
    nx, ny = maps[..., _NX, :, :], maps[..., _NY, :, :]
    out = maps.clone()
    out[..., _NX, :, :], out[..., _NY, :, :] = cos * nx - sin * ny, sin * nx + cos * ny
    return out


def _renormalise(maps: torch.Tensor) -> torch.Tensor:
    out = maps.clone()
    n = maps[..., _NRM, :, :]
    out[..., _NRM, :, :] = n / n.norm(dim=-3, keepdim=True).clamp_min(1e-8)
    return out


def hflip(scan: torch.Tensor, maps: torch.Tensor) -> Pair:
    """Mirror left-right; n_x changes sign."""
    maps = maps.flip(-1)  # a copy
    maps[..., _NX, :, :] *= -1
    return scan.flip(-1), maps


def vflip(scan: torch.Tensor, maps: torch.Tensor) -> Pair:
    """Turn upside down; n_y changes sign."""
    maps = maps.flip(-2)  # a copy
    maps[..., _NY, :, :] *= -1
    return scan.flip(-2), maps


def rot90(scan: torch.Tensor, maps: torch.Tensor, k: int) -> Pair:
    """Turn counter-clockwise (as displayed) by k quarter turns; (H,W) becomes (W,H) for odd k."""
    k %= 4
    if k == 0:
        return scan, maps
    cos, sin = ((1, 0), (0, 1), (-1, 0), (0, -1))[k]
    return torch.rot90(scan, k, dims=(-2, -1)), _turn_normals(torch.rot90(maps, k, dims=(-2, -1)), cos, sin)


def rescale(scan: torch.Tensor, maps: torch.Tensor, *, size: tuple[int, int]) -> Pair:
    """Resample both to `size` (h, w): bilinear, antialiased when shrinking; normals renormalised."""
    h, w = scan.shape[-2:]
    if (h, w) == tuple(size):
        return scan, maps
    shrink = size[0] < h or size[1] < w

    def resize(x: torch.Tensor) -> torch.Tensor:
        batched = x if x.ndim == 4 else x.unsqueeze(0)
        out = F.interpolate(batched, size=tuple(size), mode="bilinear", align_corners=False, antialias=shrink)
        return out if x.ndim == 4 else out.squeeze(0)

    return resize(scan), _renormalise(resize(maps))


def rotate_crop(scan: torch.Tensor, maps: torch.Tensor, *, degrees: float, size: int,
                center: tuple[float, float] | None = None) -> Pair:
    """The size×size patch centred at `center` (row, col; default the image centre) of the image
    turned counter-clockwise by `degrees`: bilinear resampling, normals turned and renormalised.
    Keep the patch's footprint (side size·(|cos|+|sin|) + 2) inside the image; outside it the
    border is repeated."""
    h, w = scan.shape[-2:]
    cy, cx = center if center is not None else ((h - 1) / 2, (w - 1) / 2)
    theta = math.radians(degrees)
    cos, sin = math.cos(theta), math.sin(theta)
    offsets = torch.arange(size, dtype=torch.float32, device=scan.device) - (size - 1) / 2
    py, px = -offsets.view(-1, 1), offsets.view(1, -1)  # output offsets, y up
    qx, qy = cos * px + sin * py, -sin * px + cos * py  # input offsets: R(-theta) p
    grid = torch.stack([(2 * (cx + qx) + 1) / w - 1, (2 * (cy - qy) + 1) / h - 1], dim=-1)

    def sample(x: torch.Tensor) -> torch.Tensor:
        batched = x if x.ndim == 4 else x.unsqueeze(0)
        g = grid.to(x.dtype).expand(batched.shape[0], size, size, 2)
        out = F.grid_sample(batched, g, mode="bilinear", padding_mode="border", align_corners=False)
        return out if x.ndim == 4 else out.squeeze(0)

    return sample(scan), _renormalise(_turn_normals(sample(maps), cos, sin))


# --- photometric ops: scan only -----------------------------------------------------------------

def rgb_to_hsv(rgb: torch.Tensor) -> torch.Tensor:
    """(…,3,H,W) RGB in [0,1] -> HSV with hue in [0,1)."""
    r, g, b = rgb.unbind(-3)
    maxc, minc = rgb.amax(-3), rgb.amin(-3)
    delta = maxc - minc
    safe = torch.where(delta > 0, delta, torch.ones_like(delta))
    hue = torch.where(maxc == r, (g - b) / safe, torch.where(maxc == g, 2 + (b - r) / safe, 4 + (r - g) / safe))
    hue = torch.where(delta > 0, (hue / 6) % 1.0, torch.zeros_like(hue))
    sat = torch.where(maxc > 0, delta / torch.where(maxc > 0, maxc, torch.ones_like(maxc)), torch.zeros_like(maxc))
    return torch.stack([hue, sat, maxc], dim=-3)


def hsv_to_rgb(hsv: torch.Tensor) -> torch.Tensor:
    """Inverse of rgb_to_hsv: channel n of RGB is V - V·S·clamp(min(k, 4 - k), 0, 1), k = (n' + 6H) mod 6."""
    h, s, v = (c.unsqueeze(-3) for c in hsv.unbind(-3))
    n = torch.tensor([5.0, 3.0, 1.0], dtype=hsv.dtype, device=hsv.device).view(3, 1, 1)
    k = (n + 6 * h) % 6
    return v - v * s * torch.minimum(k, 4 - k).clamp(0, 1)


def hsv_jitter(scan: torch.Tensor, *, hue: float = 0.0, saturation: float = 1.0, value: float = 1.0) -> torch.Tensor:
    """Shift hue by `hue` turns, scale saturation and value by the factors; clamped to [0,1]."""
    hsv = rgb_to_hsv(scan.clamp(0, 1))
    h, s, v = hsv.unbind(-3)
    return hsv_to_rgb(torch.stack([(h + hue) % 1.0, (s * saturation).clamp(0, 1), (v * value).clamp(0, 1)], -3))


def gaussian_blur(scan: torch.Tensor, *, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur (radius ceil(3σ), reflected borders)."""
    radius = min(math.ceil(3 * sigma), min(scan.shape[-2:]) - 1)
    if sigma <= 0 or radius < 1:
        return scan
    x = torch.arange(-radius, radius + 1, dtype=scan.dtype, device=scan.device)
    kernel = torch.exp(-0.5 * (x / sigma) ** 2)
    kernel = kernel / kernel.sum()
    batched = scan if scan.ndim == 4 else scan.unsqueeze(0)
    c = batched.shape[1]
    out = F.pad(batched, (radius, radius, radius, radius), mode="reflect")
    out = F.conv2d(out, kernel.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    out = F.conv2d(out, kernel.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)
    return out if scan.ndim == 4 else out.squeeze(0)


# --- the pipeline -------------------------------------------------------------------------------

@dataclass(frozen=True)
class AugmentConfig:
    """Settings of `Augment`; probabilities in [0,1], ranges as (low, high).

    crop: side of the square training patch (None: keep the whole image).
    scale: input pixels per output pixel, drawn uniformly (>1 zooms out: coarser resolution).
      A scan smaller than the patch's footprint is enlarged to fit.
    max_angle: arbitrary rotation drawn in ±max_angle degrees (needs `crop`).
    rot90: also turn by a random multiple of 90°; hflip/vflip: flip probabilities.
    hue (turns), saturation, value: HSV jitter amplitudes (shift ±hue, factors 1 ± amplitude).
    noise: Gaussian noise std drawn in [0, noise]; blur_prob/blur_sigma: Gaussian blur;
    erase_prob/erase_area: random erasing (Zhong et al. 2020) of a box of that area fraction,
    aspect in [0.3, 3.3], filled with uniform noise.
    """

    crop: int | None = 256
    scale: tuple[float, float] = (1.0, 2.0)
    max_angle: float = 0.0
    rot90: bool = True
    hflip: float = 0.5
    vflip: float = 0.5
    hue: float = 0.02
    saturation: float = 0.15
    value: float = 0.15
    noise: float = 0.01
    blur_prob: float = 0.2
    blur_sigma: tuple[float, float] = (0.3, 1.5)
    erase_prob: float = 0.25
    erase_area: tuple[float, float] = (0.02, 0.15)

    def __post_init__(self):
        probs = {f.name: getattr(self, f.name) for f in fields(self) if f.name in ("hflip", "vflip", "blur_prob",
                                                                                  "erase_prob")}
        bad = {k: v for k, v in probs.items() if not 0 <= v <= 1}
        if bad:
            raise UmatError(f"AugmentConfig: probabilities must be in [0,1], got {bad}")
        if self.crop is not None and self.crop < 1:
            raise UmatError(f"AugmentConfig.crop = {self.crop}: expected a positive patch side or None")
        for name in ("scale", "blur_sigma", "erase_area"):
            lo, hi = getattr(self, name)
            if not 0 <= lo <= hi or (name == "scale" and lo <= 0) or (name == "erase_area" and hi > 1):
                raise UmatError(f"AugmentConfig.{name} = {(lo, hi)}: expected 0 < low <= high")
        if self.max_angle and self.crop is None:
            raise UmatError("AugmentConfig.max_angle needs a crop: a turned whole image has empty corners")
        if min(self.hue, self.saturation, self.value, self.noise, self.max_angle) < 0:
            raise UmatError("AugmentConfig: hue, saturation, value, noise and max_angle must be >= 0")

    @classmethod
    def identity(cls, **changes) -> "AugmentConfig":
        """Every op off (then switch some on with keyword arguments)."""
        off = cls(crop=None, scale=(1.0, 1.0), rot90=False, hflip=0, vflip=0, hue=0, saturation=0, value=0,
                  noise=0, blur_prob=0, erase_prob=0)
        return replace(off, **changes)


class Augment:
    """Random geometric ops on scan and maps together, then photometric ops on the scan alone.

    A batch is augmented sample by sample with independent draws; for a batch whose outputs
    are not square (no crop), quarter turns are limited to 0° and 180° so shapes still agree.
    """

    def __init__(self, config: AugmentConfig = AugmentConfig()):
        self.config = config

    def __call__(self, scan: torch.Tensor, maps: torch.Tensor, *, generator: torch.Generator | None = None) -> Pair:
        if scan.ndim not in (3, 4) or scan.ndim != maps.ndim or scan.shape[-3] != 3 or maps.shape[-3] != 5 \
                or scan.shape[:-3] != maps.shape[:-3] or scan.shape[-2:] != maps.shape[-2:]:
            raise ValueError(f"Augment expects scan (3,H,W) and maps (5,H,W), optionally batched alike; got "
                             f"{tuple(scan.shape)} and {tuple(maps.shape)}")
        if scan.ndim == 3:
            return self._one(scan, maps, generator, batched=False)
        pairs = [self._one(s, m, generator, batched=True) for s, m in zip(scan, maps)]
        return torch.stack([p[0] for p in pairs]), torch.stack([p[1] for p in pairs])

    def _uniform(self, g: torch.Generator | None, lo: float, hi: float) -> float:
        u = float(torch.rand((), generator=g, device=g.device if g is not None else "cpu"))
        return lo + (hi - lo) * u

    def _one(self, scan: torch.Tensor, maps: torch.Tensor, g: torch.Generator | None, *, batched: bool) -> Pair:
        scan, maps = self._geometric(scan, maps, g)
        cfg = self.config
        if cfg.rot90:
            k = int(self._uniform(g, 0, 4)) % 4
            if batched and scan.shape[-2] != scan.shape[-1]:
                k = 2 * (k % 2)
            scan, maps = rot90(scan, maps, k)
        if self._uniform(g, 0, 1) < cfg.hflip:
            scan, maps = hflip(scan, maps)
        if self._uniform(g, 0, 1) < cfg.vflip:
            scan, maps = vflip(scan, maps)
        return self._photometric(scan, g), maps

    def _geometric(self, scan: torch.Tensor, maps: torch.Tensor, g: torch.Generator | None) -> Pair:
        cfg = self.config
        h, w = scan.shape[-2:]
        factor = self._uniform(g, *cfg.scale)
        if cfg.crop is None:
            return rescale(scan, maps, size=(max(1, round(h / factor)), max(1, round(w / factor))))
        degrees = self._uniform(g, -cfg.max_angle, cfg.max_angle) if cfg.max_angle else 0.0
        theta = math.radians(degrees)
        need = cfg.crop * (abs(math.cos(theta)) + abs(math.sin(theta))) + (2 if degrees else 0)
        factor = min(factor, min(h, w) / need)
        side = min(math.ceil(need * factor), h, w)  # footprint in input pixels
        top = int(self._uniform(g, 0, h - side + 1 - 1e-6))
        left = int(self._uniform(g, 0, w - side + 1 - 1e-6))
        scan, maps = scan[..., top:top + side, left:left + side], maps[..., top:top + side, left:left + side]
        out = max(math.ceil(need), round(side / factor))
        scan, maps = rescale(scan, maps, size=(out, out))
        if degrees:
            return rotate_crop(scan, maps, degrees=degrees, size=cfg.crop)
        at = (out - cfg.crop) // 2
        return scan[..., at:at + cfg.crop, at:at + cfg.crop], maps[..., at:at + cfg.crop, at:at + cfg.crop]

    def _photometric(self, scan: torch.Tensor, g: torch.Generator | None) -> torch.Tensor:
        cfg = self.config
        if cfg.hue or cfg.saturation or cfg.value:
            scan = hsv_jitter(scan, hue=self._uniform(g, -cfg.hue, cfg.hue),
                              saturation=self._uniform(g, 1 - cfg.saturation, 1 + cfg.saturation),
                              value=self._uniform(g, 1 - cfg.value, 1 + cfg.value))
        if cfg.noise:
            std = self._uniform(g, 0, cfg.noise)
            noise = torch.randn(scan.shape, generator=g, device=g.device if g is not None else "cpu")
            scan = (scan + std * noise.to(scan)).clamp(0, 1)
        if self._uniform(g, 0, 1) < cfg.blur_prob:
            scan = gaussian_blur(scan, sigma=self._uniform(g, *cfg.blur_sigma))
        if self._uniform(g, 0, 1) < cfg.erase_prob:
            scan = self._erase(scan, g)
        return scan

    def _erase(self, scan: torch.Tensor, g: torch.Generator | None) -> torch.Tensor:
        h, w = scan.shape[-2:]
        area = self._uniform(g, *self.config.erase_area) * h * w
        aspect = math.exp(self._uniform(g, math.log(0.3), math.log(3.3)))
        eh, ew = min(h, max(1, round(math.sqrt(area * aspect)))), min(w, max(1, round(math.sqrt(area / aspect))))
        top, left = int(self._uniform(g, 0, h - eh + 1 - 1e-6)), int(self._uniform(g, 0, w - ew + 1 - 1e-6))
        fill = torch.rand((*scan.shape[:-2], eh, ew), generator=g, device=g.device if g is not None else "cpu")
        scan = scan.clone()
        scan[..., top:top + eh, left:left + ew] = fill.to(scan)
        return scan
