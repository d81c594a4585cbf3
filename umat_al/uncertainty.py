"""MC Dropout on the decoder heads, and the uncertainty it measures (paper §4, Eq. 2).

Sampling.  The generator's encoder and decoder bodies are deterministic, so `mc_predict` runs
`model.trunk` ONCE, then only the pixel-wise MLP heads N times (dropout p = the model's, 0.2),
`chunk` samples per call with the features broadcast along the batch.  `mc_predict_naive` runs
the whole model N times; it is the benchmark's baseline and the equivalence test's reference.

σ per map (`sigma_maps`): the pixel-wise population std (ddof = 0) over the N samples of
roughness and specular; for normals the vector std sqrt(Σ_c var(n_c)), the RMS distance of the
unit samples from their mean vector (≈ the angular spread in radians while it is small).

σ_BRDF (`sigma_brdf`), Eq. (2), per pixel:
    u = log( sqrt( Σ_{(l,v)∈S} cbrt( std_j f_{l,v}(U_j, K) cos θ_l ) ) / |S| + ε ),  σ_BRDF = mean_xy u,
std the population std over the N samples, K the grey albedo, cos θ_l = l_z, S = LIGHT_VIEW_PAIRS,
ε = EPS = 1e-6: identical samples give exactly log ε ≈ −13.8 (not −∞), far below any real
spread (a std of 1e-9 at every pair already gives −5.4).

How it is fast (all exact, nothing approximated):
- K is constant, so the diffuse term K/π · l_z is the same in every sample wherever the n·l, n·v
  mask is; the value used is y = f·l_z − (K/π)·l_z = mask ? s·l_z : −(K/π)·l_z, whose std equals
  that of f·l_z (a shift), so the mask stays exact and only the GGX lobe s is evaluated;
- F0 is a scalar, so the three colour channels are equal: one is evaluated;
- n·l, n·v, n·h for all 50 pairs are one (150,3)@(3,chunk) matmul, and F·l_z/π one (50,2)@(2,chunk);
- the std is accumulated in one pass over the samples as sums of y − y_0 (shifted by the first
  sample, so identical samples give exactly 0) in the maps' dtype; temporaries are (|S|, chunk).
`pixels=` evaluates a fixed-seed stratified subset instead (see `stratified_pixels`): the scalar
for ranking a pool, and the pixel map at the grid's reduced resolution.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Iterator
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from typing import Protocol

import torch

from umat_al.maps import SLICES
from umat_al.render import ALPHA_MIN, GREY_ALBEDO, LIGHT_VIEW_PAIRS, SPECULAR_F0, half_vectors, light_cosine

_NRM, _RGH, _SPC = SLICES["normals"], SLICES["roughness"], SLICES["specular"]

#: ε inside Eq. (2)'s log: the floor for identical samples is log(EPS).
EPS = 1e-6
#: MC Dropout samples per prediction (N).
SAMPLES = 20
#: Elements of one (|S|, chunk) temporary of the σ_BRDF kernel: 2^16 on CPU (stays in L2), more on GPUs.
CHUNK_ELEMENTS = {"cpu": 1 << 16}
_CHUNK_ELEMENTS_OTHER = 1 << 24
#: Bytes of head activations one `mc_predict` heads call may hold (sets the default `chunk`).
HEAD_BYTES = 512 * 2**20
#: A grid pixel's deterministic head output must match the full image's to this (pixel-wise heads).
_PIXELWISE_ATOL = 1e-4


class Sampler(Protocol):
    """The generator's MC-Dropout contract (umat_al.model.Generator implements it)."""

    def trunk(self, x: torch.Tensor) -> list[torch.Tensor]: ...

    def heads(self, feats: list[torch.Tensor], *, sample: bool) -> torch.Tensor: ...

    # Optional: heads_at(feats, index, *, sample) -> the maps at the flat pixels `index` only, for
    # heads that are not pixel-wise (the generator's height-field normals); without it the heads
    # must be pixel-wise and run on features gathered at `index`.  A model whose heads_at runs
    # convolutions over the whole image first says so with heads_read_full_image = True.


@dataclass(frozen=True, eq=False)
class McPrediction:
    """One scan's MC-Dropout result.  Maps are (H,W), or (gh,gw) on the `pixel_index` grid."""

    prediction: torch.Tensor          # (5,H,W) deterministic (no dropout)
    samples: int                      # N
    sigma_maps: dict[str, torch.Tensor]  # per map of the registry (umat_al.maps.MAPS): 'normals', …
    sigma_brdf: float                 # Eq. (2)
    sigma_brdf_map: torch.Tensor      # per-pixel log term of Eq. (2)
    sigma_means: dict[str, float]     # spatial means of sigma_maps
    pixel_index: torch.Tensor | None  # (gh,gw) flat indices into H×W, None: every pixel
    timings: dict[str, float]         # seconds: trunk, heads, sigma, total


# --- σ from samples ----------------------------------------------------------------------

def stratified_pixels(height: int, width: int, pixels: int, *, seed: int = 0) -> torch.Tensor:
    """A jittered grid of about `pixels` pixels: (gh, gw) flat indices into height×width, with
    gh = round(sqrt(pixels·H/W)), gw = round(pixels/gh) (each clamped to [1, H] / [1, W]); cell
    (i, k) covers rows ⌊iH/gh⌋…⌊(i+1)H/gh⌋−1 (columns alike) and holds one uniformly drawn pixel.
    Fixed by `seed` (its own generator), so every scan of one size gets the same pixels."""
    if pixels < 1 or height < 1 or width < 1:
        raise ValueError(f"stratified_pixels: need pixels, height, width >= 1, got {pixels}, {height}, {width}")
    gh = max(1, min(height, round(math.sqrt(pixels * height / width))))
    gw = max(1, min(width, round(pixels / gh)))
    gen = torch.Generator().manual_seed(seed)
    jitter = torch.rand(2, gh, gw, generator=gen, dtype=torch.float64)
    ey = torch.arange(gh + 1) * height // gh
    ex = torch.arange(gw + 1) * width // gw
    rows = ey[:-1, None] + (jitter[0] * (ey[1:] - ey[:-1])[:, None]).long()
    cols = ex[None, :-1] + (jitter[1] * (ex[1:] - ex[:-1])[None, :]).long()
    return rows * width + cols


def gather_pixels(t: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """(..., H, W) -> (..., gh, gw): the pixels at flat `index` (gh, gw)."""
    flat = t.reshape(*t.shape[:-2], -1)
    return flat[..., index.reshape(-1).to(t.device)].reshape(*t.shape[:-2], *index.shape)


def _check_samples(samples: torch.Tensor) -> torch.Tensor:
    """Validate (N,5,H,W); half precision is computed in float32."""
    if samples.ndim != 4 or samples.shape[1] != 5 or min(samples.shape[0], *samples.shape[2:]) < 1:
        raise ValueError(f"samples must be (N,5,H,W) with N, H, W >= 1, got {tuple(samples.shape)}")
    return samples if samples.dtype in (torch.float32, torch.float64) else samples.float()


def _pair_constants(pairs: torch.Tensor, like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """dirs (3P,3) = [l; v; h], weights (P,2) = [l_z/π, l_z(1−v·h)⁵/π], masked (P,1) = −(K/π) l_z."""
    if pairs.ndim != 3 or pairs.shape[1:] != (2, 3):
        raise ValueError(f"pairs must be (P,2,3) (light, view), got {tuple(pairs.shape)}")
    light, view = pairs[:, 0].to(like), pairs[:, 1].to(like)
    h, schlick = half_vectors(light, view)
    lz = light_cosine(light)
    dirs = torch.cat([light, view, h]).contiguous()
    weights = torch.stack([lz / math.pi, lz * schlick / math.pi], dim=1).contiguous()
    return dirs, weights, (-GREY_ALBEDO / math.pi * lz)[:, None].contiguous()


def _log_spread(samples: torch.Tensor, pairs: torch.Tensor, eps: float) -> torch.Tensor:
    """Eq. (2)'s per-pixel term for samples (N,5,K) -> (K,).

    Per chunk of pixels and per sample, every op writes into one of a few preallocated (|S|·k,
    chunk) buffers (allocating a fresh 256 KB temporary per op costs more than the op itself)."""
    n_samples, _, k = samples.shape
    dirs, weights, masked = _pair_constants(pairs, samples)
    p = len(weights)
    chunk = min(k, max(1, CHUNK_ELEMENTS.get(samples.device.type, _CHUNK_ELEMENTS_OTHER) // p))
    buffer = lambda rows: samples.new_empty(rows, chunk)
    dots_buf, root_buf, y_buf, valid_buf = buffer(3 * p), buffer(2 * p), buffer(p), buffer(p)
    shift_buf, acc1_buf, acc2_buf = buffer(p), buffer(p), buffer(p)
    out = samples.new_empty(k)
    for start in range(0, k, chunk):
        part = samples[:, :, start:start + chunk]
        c = part.shape[-1]
        dots, root, y, valid = dots_buf[:, :c], root_buf[:, :c], y_buf[:, :c], valid_buf[:, :c]
        shift, acc1, acc2 = shift_buf[:, :c], acc1_buf[:, :c], acc2_buf[:, :c]
        normals = part[:, _NRM].contiguous()  # (N,3,c), normalised (norm on strided views is slow)
        normals.div_(normals.square().sum(1, keepdim=True).sqrt_().clamp_min_(1e-12))
        a2 = part[:, _RGH].square().clamp_min_(ALPHA_MIN).square_()  # α², (N,1,c)
        f0 = SPECULAR_F0 * part[:, _SPC]
        ab = torch.cat([a2 * f0, a2 * (1.0 - f0)], dim=1)  # (N,2,c): F0 and 1−F0 parts of α²F
        oma2, neg_oma2 = 1.0 - a2, a2 - 1.0
        acc1.zero_()
        acc2.zero_()
        for j in range(n_samples):
            torch.mm(dirs, normals[j], out=dots)  # n·l | n·v | n·h, (3P,c)
            cos = dots[:2 * p]
            torch.minimum(cos[:p], cos[p:], out=valid).gt_(0.0)  # 1.0 where n·l > 0 and n·v > 0
            cos.clamp_min_(0.0)  # so masked entries stay finite (root ≥ α), as in render.py
            torch.mul(cos, cos, out=root).mul_(oma2[j]).add_(a2[j]).sqrt_().add_(cos)  # c + sqrt(α² + (1−α²)c²)
            den = dots[2 * p:]
            den.mul_(den).mul_(neg_oma2[j]).add_(1.0)  # 1 − (n·h)²(1−α²), ≥ α² for unit vectors
            den.mul_(den).mul_(root[:p]).mul_(root[p:])
            torch.mm(weights, ab[j], out=y).div_(den)  # s·l_z
            y.sub_(masked).mul_(valid).add_(masked)  # f·l_z − (K/π) l_z: −(K/π) l_z where masked
            if j == 0:
                shift.copy_(y)
                continue
            y.sub_(shift)
            acc1.add_(y)
            acc2.addcmul_(y, y)
        var = acc2.div_(n_samples).sub_(acc1.div_(n_samples).square_()).clamp_min_(0.0)
        out[start:start + chunk] = var.pow_(1.0 / 6.0).sum(0).sqrt_().div_(p).add_(eps).log_()
    return out


def sigma_brdf(samples: torch.Tensor, *, pairs: torch.Tensor = LIGHT_VIEW_PAIRS, eps: float = EPS,
               pixels: int | None = None, seed: int = 0) -> tuple[float, torch.Tensor]:
    """σ_BRDF (Eq. 2) of one material's samples (N,5,H,W): (mean over pixels, the per-pixel map).

    The map is (H,W), exact.  With `pixels` < H·W only the `stratified_pixels(H, W, pixels,
    seed=seed)` grid is evaluated: the scalar is the grid's mean and the map is (gh, gw).
    """
    samples = _check_samples(samples)
    height, width = samples.shape[-2:]
    with torch.no_grad():
        if pixels is not None and pixels < height * width:
            samples = gather_pixels(samples, stratified_pixels(height, width, pixels, seed=seed))
        grid = samples.shape[-2:]
        per_pixel = _log_spread(samples.reshape(*samples.shape[:2], -1), pairs, eps).reshape(grid)
    return float(per_pixel.double().mean()), per_pixel


def _std(x: torch.Tensor) -> torch.Tensor:
    """Population variance over dim 0, of data shifted by its first entry (identical -> exactly 0)."""
    return (x - x[:1]).var(dim=0, correction=0)


def sigma_maps(samples: torch.Tensor) -> dict[str, torch.Tensor]:
    """Per-map σ of samples (N,5,H,W), each (H,W), keyed by the registry's map names: the
    population std, sqrt(Σ_c var) over a vector map's channels ('normals')."""
    samples = _check_samples(samples)
    with torch.no_grad():
        return {name: _std(samples[:, sl]).sum(0).sqrt() for name, sl in SLICES.items()}


# --- sampling ------------------------------------------------------------------------------

@contextmanager
def _inference(model: Sampler, seed: int | None, device: torch.device) -> Iterator[None]:
    """no_grad + eval mode (restored after) + an RNG forked and seeded when `seed` is given.
    A model already in eval mode is left alone (switching walks every submodule: ~4 ms for the
    tiny preset, paid per tile when a scan is predicted tile by tile)."""
    was_training = getattr(model, "training", False)
    if was_training:
        model.eval()
    devices = [device] if device.type == "cuda" else []
    fork = torch.random.fork_rng(devices=devices) if seed is not None else nullcontext()
    try:
        with torch.no_grad(), fork:
            if seed is not None:
                torch.manual_seed(seed)
            yield
    finally:
        if was_training:
            model.train(True)


def _as_batch(x: torch.Tensor) -> torch.Tensor:
    if x.ndim == 3:
        x = x[None]
    if x.ndim != 4 or x.shape[0] != 1:
        raise ValueError(f"mc_predict takes one scan, (3,H,W) or (1,3,H,W); got {tuple(x.shape)}")
    return x


def _clock(device: torch.device) -> float:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return time.perf_counter()


def _summarise(prediction: torch.Tensor, draws: torch.Tensor, index: torch.Tensor | None, *, pairs: torch.Tensor,
               eps: float, times: dict[str, float], start: float) -> McPrediction:
    t0 = _clock(draws.device)
    maps = sigma_maps(draws)
    value, pixel_map = sigma_brdf(draws, pairs=pairs, eps=eps)
    end = _clock(draws.device)
    return McPrediction(
        prediction=prediction, samples=len(draws),
        sigma_maps=maps, sigma_brdf=value, sigma_brdf_map=pixel_map,
        sigma_means={k: float(v.double().mean()) for k, v in maps.items()}, pixel_index=index,
        timings={**times, "sigma": end - t0, "total": end - start})


def _check_pixelwise(heads, feats: list[torch.Tensor], expected: torch.Tensor) -> None:
    got = heads(feats, sample=False)[0]
    worst = float((got - expected).abs().max())
    if worst > _PIXELWISE_ATOL:
        raise ValueError(f"mc_predict(pixels=...): the model's heads are not pixel-wise (a pixel's output depends "
                         f"on its neighbours, max difference {worst:.3g}); use pixels=None")


def mc_predict(model: Sampler, x: torch.Tensor, *, samples: int = SAMPLES, chunk: int | None = None,
               seed: int | None = None, pixels: int | None = None, pixel_seed: int = 0,
               pairs: torch.Tensor = LIGHT_VIEW_PAIRS, eps: float = EPS,
               index: torch.Tensor | None = None) -> McPrediction:
    """MC Dropout for one scan x (3,H,W) or (1,3,H,W): trunk once, heads `samples` times.

    `chunk` samples go through the heads per call (default: as many as HEAD_BYTES allows).
    `seed` seeds dropout in a forked RNG (the global RNG is left as it was); None uses the global RNG.
    `pixels`: sample the heads only at `stratified_pixels(H, W, pixels, seed=pixel_seed)` (the
    heads are pixel-wise MLPs, which is checked on the deterministic output); every σ is then over
    that grid and its maps are (gh, gw).  `index` gives the pixels instead: flat indices into H×W,
    of shape (gh, gw) (a tile's share of a larger grid is (1, k)).  The deterministic
    `prediction` is always full size.
    """
    if samples < 1:
        raise ValueError(f"mc_predict: samples must be >= 1, got {samples}")
    x = _as_batch(x)
    height, width = x.shape[-2:]
    start = _clock(x.device)
    with _inference(model, seed, x.device):
        feats = model.trunk(x)
        prediction = model.heads(feats, sample=False)[0]
        t_trunk = _clock(x.device)
        heads = model.heads
        if index is None and pixels is not None and pixels < height * width:
            index = stratified_pixels(height, width, pixels, seed=pixel_seed)
        if index is not None:
            if index.ndim != 2 or index.numel() < 1:
                raise ValueError(f"mc_predict: index must be (gh, gw) with at least one pixel, "
                                 f"got {tuple(index.shape)}")
            at = getattr(model, "heads_at", None)
            if at is None:  # pixel-wise heads: their inputs are gathered once
                feats = [gather_pixels(f, index) for f in feats]
            else:  # heads that read a pixel's neighbours too (normals from a height field)
                heads = functools.partial(at, index=index)
            _check_pixelwise(heads, feats, gather_pixels(prediction, index))
        if chunk is None:
            full = index is None or getattr(model, "heads_read_full_image", False)
            pixels_run = height * width if full else index.numel()
            per_sample = 8 * sum(f.shape[1] * pixels_run * f.element_size() for f in feats)
            chunk = max(1, min(samples, HEAD_BYTES // max(per_sample, 1)))
        draws = None
        for first in range(0, samples, chunk):
            k = min(chunk, samples - first)
            out = heads([f.expand(k, *f.shape[1:]) for f in feats], sample=True)
            if draws is None:
                draws = out.new_empty(samples, *out.shape[1:])
            draws[first:first + k] = out
        t_heads = _clock(x.device)
    times = {"trunk": t_trunk - start, "heads": t_heads - t_trunk}
    return _summarise(prediction, draws, index, pairs=pairs, eps=eps, times=times, start=start)


def mc_predict_naive(model: Sampler, x: torch.Tensor, *, samples: int = SAMPLES, seed: int | None = None,
                     pixels: int | None = None, pixel_seed: int = 0, pairs: torch.Tensor = LIGHT_VIEW_PAIRS,
                     eps: float = EPS) -> McPrediction:
    """The baseline: the whole model (trunk + heads with dropout) run `samples` times, batch 1.

    With `chunk=1`, the same `seed` and no `pixels`, `mc_predict` draws the same dropout masks in
    the same order and returns the same samples.  With `pixels`, the σ are taken on the same grid
    from full-size samples.  Timings: 'trunk' is the deterministic forward, 'heads' the N forwards.
    """
    if samples < 1:
        raise ValueError(f"mc_predict_naive: samples must be >= 1, got {samples}")
    x = _as_batch(x)
    height, width = x.shape[-2:]
    start = _clock(x.device)
    with _inference(model, seed, x.device):
        prediction = model.heads(model.trunk(x), sample=False)[0]
        t_forward = _clock(x.device)
        draws = torch.stack([model.heads(model.trunk(x), sample=True)[0] for _ in range(samples)])
        t_heads = _clock(x.device)
    index = None
    if pixels is not None and pixels < height * width:
        index = stratified_pixels(height, width, pixels, seed=pixel_seed)
        draws = gather_pixels(draws, index)
    times = {"trunk": t_forward - start, "heads": t_heads - t_forward}
    return _summarise(prediction, draws, index, pairs=pairs, eps=eps, times=times, start=start)
