"""A scan's prediction as a folder of files (`umat-al predict`): maps, σ maps, three re-renders
under raking and overhead lights, and result.json (σ_BRDF, the model, timings; the expected
L_BRDF where the model's round calibrated σ_BRDF)."""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np
import OpenEXR
import torch

from umat_al import io, mapio
from umat_al.calibration import expected_error
from umat_al.checkpoint import write_json_atomic
from umat_al.infer import predict_tiled
from umat_al.io import atomic
from umat_al.maps import MapStack
from umat_al.render import render

#: Lights of the three re-renders (tangent frame, +Z out of the surface); the view is straight down.
RELIGHTS = {"raking_left": (-0.87, 0.0, 0.5), "raking_top": (0.0, 0.87, 0.5), "overhead": (0.25, 0.25, 0.93)}


def relight(maps: np.ndarray, albedo: np.ndarray, light: tuple[float, float, float], *,
            rows: int = 256) -> np.ndarray:
    """(3,H,W) radiance of the maps with the scan as albedo under a light of intensity π, viewed
    from +Z (so a white Lambertian surface lit from overhead is 1); computed in row chunks."""
    lv = torch.tensor([light], dtype=torch.float32)
    lv = lv / lv.norm(dim=1, keepdim=True)
    view = torch.tensor([[0.0, 0.0, 1.0]])
    out = np.empty_like(albedo, dtype=np.float32)
    m, a = torch.from_numpy(maps), torch.from_numpy(np.ascontiguousarray(albedo, dtype=np.float32))
    for top in range(0, maps.shape[1], rows):
        sl = slice(top, top + rows)
        img = render(m[None, :3, sl], m[None, 3:4, sl], m[None, 4:5, sl], a[None, :, sl], lv, view)
        out[:, sl] = (math.pi * img[0, 0]).numpy()
    return out


def _scaled(sigma: np.ndarray) -> tuple[np.ndarray, float]:
    """σ map scaled to [0,1] by its maximum, for a preview; (scaled, scale)."""
    top = float(np.nanmax(sigma)) if sigma.size else 0.0
    return (sigma / top if top > 0 else sigma), top


def _write_exr(path, channels: dict[str, np.ndarray]) -> None:
    """A float32 EXR of named single-channel planes (the σ maps), written atomically."""
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    planes = {k: np.ascontiguousarray(v, dtype=np.float32) for k, v in channels.items()}
    atomic(path, lambda tmp: OpenEXR.File(header, planes).write(tmp))


def save_prediction(model: torch.nn.Module, scan_path, out_dir, *, samples: int = 20, tile: int = 512,
                    overlap: int = 64, seed: int = 0, calibration=None) -> dict:
    """Predict one scan file and write out_dir/{maps.exr, *.png, sigma.exr, render_*.png, result.json};
    with a `calibration` (umat_al.calibration.Calibration) and σ, the result holds the expected
    L_BRDF and its interval too."""
    scan = io.read_scan(scan_path)
    pred = predict_tiled(model, scan.rgb, tile=tile, overlap=overlap, samples=samples, seed=seed)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    stack = MapStack.from_array(pred.maps)
    files = [p.name for p in mapio.write_maps(out / "maps.exr", stack)]
    files.append(io.write_preview(out / "scan.png", scan.rgb, srgb=True).name)
    for m, arr in stack.arrays():
        files.append(io.write_preview(out / f"{m.tag}.png", m.encode(arr), srgb=False).name)
    scales = {}
    if pred.sigma is not None:
        for name, s in {**pred.sigma, "brdf": pred.sigma_brdf_map}.items():
            shown = s - s.min() if name == "brdf" else s  # σ_BRDF is a log: shown from its minimum
            scaled, scales[name] = _scaled(shown)
            files.append(io.write_preview(out / f"sigma_{name}.png", scaled, srgb=False).name)
        _write_exr(out / "sigma.exr", {**{f"sigma.{k}": v[0] for k, v in pred.sigma.items()},
                                        "sigma_brdf.Y": pred.sigma_brdf_map[0]})
        files.append("sigma.exr")
    t = time.perf_counter()
    for name, light in RELIGHTS.items():
        files.append(io.write_preview(out / f"render_{name}.png", relight(pred.maps, scan.rgb, light)).name)
    result = {"scan": str(Path(scan_path).resolve()), "size": list(scan.size), "ppi": scan.ppi,
              "model": getattr(model, "checkpoint", None), "samples": samples, "tile": tile, "overlap": overlap,
              "sigma_brdf": pred.sigma_brdf, "sigma": pred.sigma_means,
              "sigma_preview_scale": scales or None, "lights": RELIGHTS,
              "timings": {**pred.timings, "render_s": time.perf_counter() - t}, "files": files}
    if calibration is not None and pred.sigma_brdf is not None:
        expected, low, high = expected_error(calibration, pred.sigma_brdf)
        result.update(expected_l_brdf=expected, expected_low=low, expected_high=high, expected_level=calibration.level)
    write_json_atomic(out / "result.json", result)
    return result
