"""Measuring a model: σ of one scan, the test-split metrics of a round beside the trivial
predictor's, how well σ_BRDF tracks the error, the pool's embedding map.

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
from umat_al.maps import MAPS

@dataclass(frozen=True)
class Uncertainty:
    sigma_brdf: float
    sigma: dict[str, float]  # mean σ per map, keyed by the registry's names (umat_al.maps.MAPS)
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
    return Uncertainty(store_value(pred.sigma_brdf), {m.name: store_value(means.get(m.name)) for m in MAPS},
                       shrink(np.asarray(pred.sigma_brdf_map, np.float32), map_side)[0])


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


#: The metrics the trivial predictor is scored on (Round.metrics["test"]["trivial_" + name]).
TRIVIAL_NAMES = ("l_brdf", "angular_deg", "rough_l1", "spec_l1")
#: The skills (Round.metrics["test"]["skill_" + name]) that must be positive, and how people call them.
SKILL_NAMES = {"l_brdf": "L_BRDF", "angular_deg": "angular error"}


def pool_means(maps_paths) -> tuple[float, float]:
    """(roughness, specular): the means over measured map stacks (files that
    umat_al.mapio.read_maps reads), each stack weighted equally: the trivial predictor's constants."""
    from umat_al import mapio
    from umat_al.metrics import stack_means

    return stack_means(mapio.read_maps(path).to_array() for path in maps_paths)


def _mean(values) -> float | None:
    return float(np.nanmean(values)) if len(values) else None


def _beside_trivial(rows: list[dict], summary: dict[str, Any]) -> dict[str, Any]:
    """trivial_* (means over the test materials) and skill_* of the model's means."""
    from umat_al.metrics import skill

    out: dict[str, Any] = {f"trivial_{k}": _mean([r[f"trivial_{k}"] for r in rows if r[f"trivial_{k}"] is not None])
                           for k in TRIVIAL_NAMES}
    out.update({f"skill_{k}": skill(summary[k], out[f"trivial_{k}"]) for k in SKILL_NAMES})
    return out


def material_rows(model, pairs, *, samples: int, tile: int, overlap: int, seed: int, pixels: int = 0,
                  trivial: tuple[float, float] | None = None) -> list[dict[str, Any]]:
    """umat_al.evaluation.material_row of each of `pairs` ((code, family, scan, maps)), σ on the
    campaign's pixel grid (`pixels`), the overlap capped at a quarter of the tile."""
    from umat_al.evaluation import material_row

    return [material_row(model, code, family, scan, maps, samples=samples, tile=tile, overlap=min(overlap, tile // 4),
                         seed=seed, pixels=pixels, trivial=trivial) for code, family, scan, maps in pairs]


def test_metrics(model, test, everyone, *, samples: int, tile: int, overlap: int, seed: int,
                 pixels: int = 0, trivial: tuple[float, float] | None = None) -> dict[str, Any]:
    """Table-2 metrics, L_BRDF, artifact rate over the test split, and how well σ_BRDF tracks
    L_BRDF (umat_al.metrics.sigma_brdf_quality: Pearson, Spearman, AUSE, top-k capture).

    With `trivial` = (roughness, specular) (`pool_means` of the training set), the trivial
    predictor is measured on the same materials: trivial_* keys and skill_l_brdf,
    skill_angular_deg (1 − metric/trivial); without it, those are None.  Returns {"test": the
    summary, "per_material": rows, "sparsification": the curves, "embedding": the pool's map}.
    """
    from umat_al import metrics as M

    rows = material_rows(model, test, samples=samples, tile=tile, overlap=overlap, seed=seed, pixels=pixels,
                         trivial=trivial)
    summary: dict[str, Any] = {k: _mean([r[k] for r in rows]) for k in M.TABLE2_KEYS}
    summary["artifact_rate"] = float(np.mean([r["artifact"] for r in rows])) if rows else None
    summary.update(_beside_trivial(rows, summary))
    quality = M.sigma_brdf_quality(rows)
    curves = quality.pop("sparsification")
    summary.update(quality)
    per = [{k: r.get(k) for k in ("code", "family", "l_brdf", "angular_deg", "rough_l1", "spec_l1", "sigma_brdf",
                                  "trivial_l_brdf", "trivial_angular_deg")} for r in rows]
    return {"test": summary, "per_material": per, "sparsification": curves,
            "embedding": embedding(model, everyone, side=tile)}


def calibrate(model, val, per_material: list[dict[str, Any]], *, samples: int, tile: int, overlap: int,
              seed: int, pixels: int = 0) -> dict[str, Any]:
    """σ_BRDF read as an expected L_BRDF (umat_al.calibration): fitted on the validation
    carve-out `val` ((code, family, scan, maps), measured pool materials the model did not fit),
    checked on the test split's `per_material` rows.  Returns {"fit": the Calibration as a dict
    or None, "why_not": why there is none, "validation": [{code, sigma_brdf, l_brdf}], "test":
    calibration.reliability on the test split (None without a fit)}."""
    from umat_al import calibration

    rows = material_rows(model, val, samples=samples, tile=tile, overlap=overlap, seed=seed, pixels=pixels)
    points = [{"code": r["code"], "sigma_brdf": r["sigma_brdf"], "l_brdf": r["l_brdf"]} for r in rows]
    try:
        cal = calibration.fit([p["sigma_brdf"] for p in points], [p["l_brdf"] for p in points])
    except calibration.CannotCalibrate as e:
        return {"fit": None, "why_not": str(e), "validation": points, "test": None}
    tested = [r for r in per_material if r.get("sigma_brdf") is not None and r.get("l_brdf") is not None]
    return {"fit": cal.as_dict(), "why_not": None, "validation": points,
            "test": calibration.reliability(cal, [r["sigma_brdf"] for r in tested], [r["l_brdf"] for r in tested])}


def round_calibration(metrics: dict[str, Any] | None):
    """The umat_al.calibration.Calibration in a round's metrics (`calibrate`), or None (too few
    validation materials, or a round evaluated before rounds calibrated)."""
    from umat_al.calibration import Calibration

    fitted = ((metrics or {}).get("calibration") or {}).get("fit")
    return Calibration.from_dict(fitted) if fitted else None


def behind_trivial(test: dict[str, Any]) -> dict[str, float]:
    """The skills of a round's test summary that are <= 0 (name as people say it -> skill): where
    the model does not beat the trivial predictor.  Missing skills judge nothing."""
    return {label: test[f"skill_{k}"] for k, label in SKILL_NAMES.items()
            if isinstance(test.get(f"skill_{k}"), (int, float)) and test[f"skill_{k}"] <= 0}


def headline(test: dict[str, Any]) -> str:
    """The test summary in a few words, "L_BRDF 0.2907, skill 0.0707; angular error 23.5°, skill
    0.0147" (what is missing is left out)."""
    parts = []
    for key, (label, unit) in {"l_brdf": ("L_BRDF", ""), "angular_deg": ("angular error", "°")}.items():
        value, gain = test.get(key), test.get(f"skill_{key}")
        if isinstance(value, (int, float)):
            gain_text = f", skill {gain:.3g}" if isinstance(gain, (int, float)) else ""
            parts.append(f"{label} {value:.4g}{unit}{gain_text}")
    return "; ".join(parts)


def trivial_warning(test: dict[str, Any], *, who: str = "the model") -> str | None:
    """A one-line `warning: …` when the model does not beat the trivial predictor, else None."""
    behind = behind_trivial(test)
    if not behind:
        return None
    skills = " and ".join(f"{label} (skill {value:.3g})" for label, value in behind.items())
    return (f"warning: {who} does not beat the trivial predictor (flat normals, the pool's mean roughness "
            f"and specular) on {skills}; its σ_BRDF and picks rest on a model that has not learned")


#: A family's first test material comes at this many materials (catalog.splits: round(10% of n), half to even).
FIRST_TEST_AT = 6


def untested_warning(n_test: int, *, who: str = "the round") -> str | None:
    """A one-line `warning: …` when an evaluation had no test material to measure, else None."""
    if n_test:
        return None
    return (f"warning: {who} was evaluated on 0 test materials: no measured material is in the test split "
            f"(a family gets its first at {FIRST_TEST_AT} materials; import the test materials' measurements), "
            f"so no metric says how good its model is")


def train_curve(run: Path) -> list[dict[str, float]]:
    """The training losses the trainer logged (history.json), one row per log interval."""
    try:
        return list(json.loads((run / "history.json").read_text()).get("train", []))
    except (OSError, ValueError):
        return []
