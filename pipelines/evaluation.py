"""Measuring a model: σ of one scan, the test-split metrics of a round, the pool's embedding map.

What `pipelines.jobs` computes with a trained generator, kept apart from the catalog work:
nothing here touches the database.  σ comes from MC Dropout (`umat_al.uncertainty`) on a
fixed-seed pixel grid over the whole scan (`pixels=`, the campaign's `score_pixels`), every
tile of a large scan sampling its share (`umat_al.infer.predict_tiled`).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from pipelines.workspace import shrink

@dataclass(frozen=True)
class Uncertainty:
    sigma_brdf: float
    sigma_normals: float
    sigma_rough: float
    sigma_spec: float
    sigma_map: np.ndarray  # (h,w), shrunk for display


def _predict(model, scan_path: Path, *, samples: int, tile: int, overlap: int, seed: int, pixels: int = 0):
    """Maps and σ of one scan, predicted tile by tile.  With `pixels` > 0, σ comes from a
    fixed-seed stratified grid of about that many pixels over the whole scan, each tile
    sampling its share (umat_al.infer.predict_tiled, `pixels=`): the ranking scalar at ~1.1-1.9x
    the cost of one forward instead of ~10x (bench/bench_uncertainty.py, bench/bench_tiled.py),
    and σ maps at the grid's resolution, enough for thumbnails."""
    from umat_al import io as images
    from umat_al.infer import predict_tiled

    scan = images.read_scan(scan_path)
    return scan, predict_tiled(model, scan.rgb, tile=tile, overlap=min(overlap, tile // 4), samples=samples,
                               seed=seed, pixels=pixels or None)


def store_value(x: float | None) -> float:
    """Scores are NOT NULL: a non-finite σ is stored as −inf (ranked last by every strategy)."""
    return float(x) if x is not None and np.isfinite(x) else float("-inf")


def uncertainty(model, scan_path: Path, *, samples: int, tile: int, overlap: int, seed: int,
                map_side: int, pixels: int = 0) -> Uncertainty:
    """σ_BRDF, the per-map mean σ and the σ_BRDF pixel map of one scan (MC Dropout)."""
    _, pred = _predict(model, scan_path, samples=samples, tile=tile, overlap=overlap, seed=seed, pixels=pixels)
    means = pred.sigma_means or {}
    per = {key: next((v for k, v in means.items() if k.startswith(prefix)), None)
           for key, prefix in (("n", "norm"), ("r", "rough"), ("s", "spec"))}
    return Uncertainty(store_value(pred.sigma_brdf), store_value(per["n"]), store_value(per["r"]),
                       store_value(per["s"]), shrink(np.asarray(pred.sigma_brdf_map, np.float32), map_side)[0])


def finite(obj: Any) -> Any:
    """JSON-safe: non-finite floats become None, numpy scalars become Python numbers."""
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _pca2(x: np.ndarray) -> np.ndarray:
    """(N,D) -> (N,2) principal coordinates, signs fixed (largest loading positive)."""
    if len(x) < 2:
        return np.zeros((len(x), 2))
    x = x - x.mean(axis=0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    vt = vt[:2] * np.sign(vt[:2, [np.argmax(np.abs(v)) for v in vt[:2]]].diagonal())[:, None]
    out = x @ vt.T
    return np.pad(out, ((0, 0), (0, 2 - out.shape[1])))


def embedding(model, everyone, *, side: int) -> dict[str, Any]:
    """Generator.embed of every pool and test scan (centre crop of `side`), reduced to 2-D by PCA."""
    import torch

    from umat_al import io as images

    vecs = []
    with torch.inference_mode():
        for _, _, _, path in everyone:
            rgb = images.read_scan(path).rgb
            h, w = rgb.shape[1:]
            t, l = max(0, (h - side) // 2), max(0, (w - side) // 2)
            crop = torch.from_numpy(np.ascontiguousarray(rgb[:, t:t + side, l:l + side]))[None]
            vecs.append(model.embed(crop)[0].double().numpy())
    xy = _pca2(np.stack(vecs)) if vecs else np.zeros((0, 2))
    return {"method": "pca", "points": [{"code": c, "family": f, "x": float(x), "y": float(y), "picked": False,
                                         "split": split} for (c, f, split, _), (x, y) in zip(everyone, xy)]}


#: Round.metrics names (contract) of metrics.table2's keys.
TABLE2_NAMES = {"l_brdf": "l_brdf", "angular_deg": "angular_deg", "l1_roughness": "rough_l1",
                "rho_roughness": "rough_rho", "l1_specular": "spec_l1", "rho_specular": "spec_rho"}


def test_metrics(model, test, everyone, *, samples: int, tile: int, overlap: int, seed: int,
                 pixels: int = 0) -> dict[str, Any]:
    """Table-2 metrics, L_BRDF, artifact rate and Pearson(σ_BRDF, L_BRDF) over the test split."""
    import torch

    from umat_al import mapio
    from umat_al import metrics as M

    rows, flags = [], []
    for code, family, scan_path, maps_path in test:
        scan, pred = _predict(model, scan_path, samples=samples, tile=tile, overlap=overlap, seed=seed,
                              pixels=pixels)
        gt = torch.from_numpy(mapio.read_maps(maps_path).to_array())
        est = torch.from_numpy(np.ascontiguousarray(pred.maps, dtype=np.float32))
        t2 = M.table2(gt, est)
        flags.append(bool(M.artifacts(torch.from_numpy(scan.rgb), est, ppi=scan.ppi)["artifact"]))
        rows.append({"code": code, "family": family, **{TABLE2_NAMES[k]: v for k, v in t2.items()},
                     "sigma_brdf": pred.sigma_brdf})
    summary: dict[str, Any] = {k: float(np.nanmean([r[k] for r in rows])) if rows else None
                               for k in TABLE2_NAMES.values()}
    summary["artifact_rate"] = float(np.mean(flags)) if flags else None
    summary["pearson_sigma_lbrdf"] = (M.pearson(torch.tensor([r["sigma_brdf"] for r in rows]),
                                                torch.tensor([r["l_brdf"] for r in rows]))
                                      if len(rows) >= 2 else None)
    per = [{k: r.get(k) for k in ("code", "family", "l_brdf", "angular_deg", "rough_l1", "spec_l1", "sigma_brdf")}
           for r in rows]
    return {"test": summary, "per_material": per, "embedding": embedding(model, everyone, side=tile)}


def train_curve(run: Path) -> list[dict[str, float]]:
    """The training losses the trainer logged (history.json), one row per log interval."""
    try:
        return list(json.loads((run / "history.json").read_text()).get("train", []))
    except (OSError, ValueError):
        return []
