"""Tiled prediction: maps (and MC-Dropout σ) of a scan of any size, in memory bounded by the tile.

The scan is cut into T×T tiles overlapping by at least O pixels (O <= T/2; a tile shrinks to
the image where the image is smaller; the last tile of a row or column is moved back to end
at the image border, so it may overlap more).  Each tile's output is weighted by a separable window that is 1 in the tile's
middle and rises as sin² over the O pixels of every side that has a neighbouring tile (sides
on the image border stay 1), so two tiles overlapping by exactly O sum to 1 and any larger
overlap is normalised by the summed weights.  Tiles go through the network `batch` at a time
and are accumulated into the output arrays; blended normals are renormalised to unit length.
With `samples` > 0, every tile goes through `umat_al.uncertainty.mc_predict`, and its
prediction, per-map σ and σ_BRDF pixel map are blended with the same window.  σ_BRDF of the
image is the mean of the blended pixel map (the per-pixel log of Eq. 2, averaged over pixels).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from umat_al.errors import UmatError
from umat_al.maps import N_CHANNELS, SLICES
from umat_al.uncertainty import mc_predict, stratified_pixels


@dataclass
class TiledPrediction:
    """maps (5,H,W) float32 in CHANNELS order; σ fields are None unless samples > 0."""

    maps: np.ndarray
    sigma: dict[str, np.ndarray] | None = None  # name -> (1,H,W)
    sigma_brdf_map: np.ndarray | None = None  # (1,H,W), per-pixel log value of Eq. 2
    sigma_brdf: float | None = None
    sigma_means: dict[str, float] | None = None  # name -> mean σ over pixels
    timings: dict[str, float] = field(default_factory=dict)
    pixel_index: torch.Tensor | None = None  # (gh,gw) flat indices of the σ grid (pixels=); None: every pixel


def tile_starts(length: int, tile: int, overlap: int) -> list[int]:
    """Start offsets of tiles of size min(tile, length) covering [0, length) with >= overlap shared."""
    if length <= tile:
        return [0]
    stride = tile - overlap
    starts = list(range(0, length - tile, stride))
    return starts + [length - tile]


def _ramp(size: int, overlap: int, *, left: bool, right: bool) -> torch.Tensor:
    """1-D window (size,): sin² rise over `overlap` pixels on each side that has a neighbour."""
    w = torch.ones(size, dtype=torch.float32)
    o = min(overlap, size // 2)
    if o > 0:
        rise = torch.sin(0.5 * math.pi * (torch.arange(o, dtype=torch.float32) + 0.5) / o) ** 2
        if left:
            w[:o] = rise
        if right:
            w[size - o:] = rise.flip(0)
    return w


def blend_window(top: int, left: int, th: int, tw: int, height: int, width: int,
                 overlap: int) -> torch.Tensor:
    """(1,th,tw) weights of the tile at (top, left) in an image of (height, width)."""
    wy = _ramp(th, overlap, left=top > 0, right=top + th < height)
    wx = _ramp(tw, overlap, left=left > 0, right=left + tw < width)
    return (wy[:, None] * wx[None, :])[None]


def _as_tensor(scan_rgb) -> torch.Tensor:
    x = torch.as_tensor(np.asarray(scan_rgb, dtype=np.float32)) if not torch.is_tensor(scan_rgb) \
        else scan_rgb.detach().float().cpu()
    if x.ndim != 3 or x.shape[0] != 3:
        raise UmatError(f"predict_tiled expects a (3,H,W) RGB scan, got shape {tuple(x.shape)}")
    return x


def owners(coords: torch.Tensor, starts: list[int], tile: int) -> torch.Tensor:
    """Which tile (index into `starts`) owns each coordinate: the boundary between neighbouring
    tiles is the middle of their overlap, so every coordinate lies inside its owner."""
    bounds = torch.tensor([(a + tile + b) // 2 for a, b in zip(starts, starts[1:])], dtype=coords.dtype)
    return torch.bucketize(coords, bounds, right=True)


def predict_tiled(model: torch.nn.Module, scan_rgb, *, tile: int = 512, overlap: int = 64,
                  samples: int = 0, batch: int = 1, seed: int | None = 0,
                  chunk: int | None = None, pixels: int | None = None, pixel_seed: int = 0) -> TiledPrediction:
    """Maps of a whole scan (3,H,W) predicted tile by tile; σ too when `samples` > 0.

    `overlap` is capped at tile // 2.  `batch` tiles go through the network at once (the peak
    memory is about `batch` times one tile's activations: ~1 GB for a 512² tile of the paper
    preset).  `seed` fixes the MC-Dropout masks (tile k uses seed + k), so a repeated call
    gives the same σ.  `chunk` is passed to mc_predict (how many samples run at once).

    `pixels` (with `samples`): σ only at `stratified_pixels(H, W, pixels, seed=pixel_seed)`,
    the image's grid, each grid pixel sampled by the one tile that owns it (`owners`): the
    heads run N times on those pixels only, so σ costs about one forward per tile instead of
    ~N/2.  The σ fields are then (1,gh,gw) on that grid (`pixel_index`); the maps stay full size.
    An image that is one tile gets exactly `mc_predict(..., pixels=pixels)`.
    """
    if tile < 8 or overlap < 0:
        raise UmatError(f"tile must be >= 8 and overlap >= 0; got tile={tile}, overlap={overlap}")
    overlap = min(overlap, tile // 2)
    if samples < 0 or batch < 1:
        raise UmatError(f"samples must be >= 0 and batch >= 1; got samples={samples}, batch={batch}")
    t0 = time.perf_counter()
    x = _as_tensor(scan_rgb)
    _, height, width = x.shape
    th, tw = min(tile, height), min(tile, width)
    rows, cols = tile_starts(height, tile, overlap), tile_starts(width, tile, overlap)
    boxes = [(t, l) for t in rows for l in cols]
    grid = None
    if samples > 0 and pixels is not None and pixels < height * width:
        grid = stratified_pixels(height, width, pixels, seed=pixel_seed)
        gy, gx = grid // width, grid % width
        owner = owners(gy, rows, th) * len(cols) + owners(gx, cols, tw)  # box index of each grid pixel
        on_grid: dict[str, torch.Tensor] = {}
    acc = {"maps": torch.zeros(N_CHANNELS, height, width)}
    weight = torch.zeros(1, height, width)

    def add(name: str, value: torch.Tensor, top: int, left: int, win: torch.Tensor) -> None:
        value = value.reshape(-1, th, tw).float()
        if name not in acc:
            acc[name] = torch.zeros(value.shape[0], height, width)
        acc[name][:, top:top + th, left:left + tw] += value * win

    was_training = model.training
    model.eval()
    model_s = 0.0
    try:
        with torch.no_grad():
            if samples == 0:
                for i in range(0, len(boxes), batch):
                    group = boxes[i:i + batch]
                    xb = torch.stack([x[:, t:t + th, l:l + tw] for t, l in group])
                    t1 = time.perf_counter()
                    yb = model(xb)
                    model_s += time.perf_counter() - t1
                    for (t, l), y in zip(group, yb):
                        win = blend_window(t, l, th, tw, height, width, overlap)
                        add("maps", y, t, l, win)
                        weight[:, t:t + th, l:l + tw] += win
            else:
                for k, (t, l) in enumerate(boxes):
                    t1 = time.perf_counter()
                    win = blend_window(t, l, th, tw, height, width, overlap)
                    mine = None
                    if grid is not None:
                        mine = owner == k
                        if not bool(mine.any()):  # a tile whose share of the grid is empty
                            add("maps", model(x[None, :, t:t + th, l:l + tw])[0], t, l, win)
                            weight[:, t:t + th, l:l + tw] += win
                            model_s += time.perf_counter() - t1
                            continue
                    local = None if mine is None else ((gy[mine] - t) * tw + gx[mine] - l)[None]
                    mc = mc_predict(model, x[:, t:t + th, l:l + tw], samples=samples,
                                    seed=None if seed is None else seed + k, index=local,
                                    **({} if chunk is None else {"chunk": chunk}))
                    model_s += time.perf_counter() - t1
                    add("maps", torch.as_tensor(mc.prediction), t, l, win)
                    weight[:, t:t + th, l:l + tw] += win
                    sigmas = {**{f"sigma.{n}": v for n, v in mc.sigma_maps.items()}, "sigma_brdf": mc.sigma_brdf_map}
                    for name, value in sigmas.items():
                        value = torch.as_tensor(value).float()
                        if mine is None:
                            add(name, value, t, l, win)
                        else:
                            on_grid.setdefault(name, torch.zeros(grid.shape))[mine] = value.reshape(-1)
    finally:
        model.train(was_training)
    for v in acc.values():
        v /= weight
    if grid is not None:
        acc.update({name: v[None] for name, v in on_grid.items()})
    maps = acc.pop("maps")
    nrm = SLICES["normals"]
    maps[nrm] /= maps[nrm].norm(dim=0, keepdim=True).clamp_min(1e-6)
    out = TiledPrediction(maps=maps.numpy(), timings={
        "model_s": model_s, "tiles": float(len(boxes)), "tile_h": float(th), "tile_w": float(tw),
        "overlap": float(overlap)})
    if samples > 0:
        out.sigma = {k.removeprefix("sigma."): v.numpy() for k, v in acc.items() if k.startswith("sigma.")}
        out.sigma_means = {k: float(v.mean()) for k, v in out.sigma.items()}
        out.sigma_brdf_map = acc["sigma_brdf"].numpy()
        out.sigma_brdf = float(acc["sigma_brdf"].double().mean())
        out.pixel_index = grid
    out.timings["total_s"] = time.perf_counter() - t0
    return out
