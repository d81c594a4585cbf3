"""Measuring a model for a round: σ of one scan, the test-split metrics beside the trivial
predictor's, how well σ_BRDF tracks the error, the calibration of σ_BRDF, the pool's embedding map.

What `pipelines.jobs` computes with a trained generator, kept apart from the catalog work:
nothing here touches the database.  σ comes from MC Dropout (`umat_al.uncertainty`) on a
fixed-seed pixel grid over the whole scan (`pixels=`, the campaign's `score_pixels`), every
tile of a large scan sampling its share (`umat_al.infer.predict_tiled`).  The rows and their
summary are `umat_al.evaluation`'s, the same as `umat-al evaluate`'s; what the stored metrics
say (verdicts, warnings) is `pipelines.round_metrics`.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipelines.round_metrics import store_value
from pipelines.workspace import shrink
from umat_al import calibration, io, mapio
from umat_al.evaluation import embed_scan, material_row, recorded_embeddings, summarise
from umat_al.infer import predict_tiled
from umat_al.maps import MAPS
from umat_al.model.presets import build_generator
from umat_al.metrics import stack_means


@dataclass(frozen=True)
class Uncertainty:
    sigma_brdf: float
    sigma: dict[str, float]  # mean σ per map, keyed by the registry's names (umat_al.maps.MAPS)
    sigma_map: np.ndarray  # (h,w), shrunk for display
    embedding: list[float] | None = None  # the scan's embedding as Score.embedding stores it


def uncertainty(model, scan_path: Path, *, samples: int, tile: int, overlap: int, seed: int,
                map_side: int, pixels: int = 0) -> Uncertainty:
    """σ_BRDF, the per-map mean σ, the σ_BRDF pixel map and the embedding of one scan (MC
    Dropout), predicted tile by tile.  With `pixels` > 0, σ comes from a fixed-seed stratified
    grid of about that many pixels over the whole scan, each tile sampling its share
    (umat_al.infer.predict_tiled, `pixels=`): the ranking scalar at ~1.1-1.9x the cost of one
    forward instead of ~10x (bench/bench_uncertainty.py, bench/bench_tiled.py), and σ maps at
    the grid's resolution, enough for thumbnails.

    The embedding (what `sigma_brdf_density` and `sigma_brdf_kmeanspp` rank by) is read from
    the encoder passes σ already makes (`umat_al.evaluation.recorded_embeddings`): the mean over
    the scan's tiles of `Generator.embed` of each, for a scan of one tile exactly its
    `Generator.embed`.  It costs nothing measurable (the mean of the bottleneck over its
    pixels: −2%…+2% of σ's 0.35 s per 256² scan, tiny preset, noise), where a separate
    `embed_scan` of the 256² scan would cost 16% of σ for the tiny preset, 29% for small and
    45% for base (docs/benchmarks.md)."""
    scan = io.read_scan(scan_path)
    with recorded_embeddings(model) as seen:
        pred = predict_tiled(model, scan.rgb, tile=tile, overlap=min(overlap, tile // 4), samples=samples,
                             seed=seed, pixels=pixels or None)
    means = pred.sigma_means or {}
    return Uncertainty(store_value(pred.sigma_brdf), {m.name: store_value(means.get(m.name)) for m in MAPS},
                       shrink(np.asarray(pred.sigma_brdf_map, np.float32), map_side)[0],
                       stored_embedding(np.mean(seen, axis=0) if seen else None))


def stored_embedding(vector: np.ndarray | None) -> list[float] | None:
    """An embedding as Score.embedding holds it: a JSON list of floats (7 significant digits,
    float32's), or None where there is none or it is not finite (JSON has no NaN; a strategy
    reads None as "no usable embedding" and says so)."""
    if vector is None:
        return None
    vector = np.asarray(vector, dtype=np.float64).ravel()
    return [float(f"{v:.7g}") for v in vector] if len(vector) and np.isfinite(vector).all() else None


def untrained_embeddings(preset: str, generator: dict[str, Any], *, seed: int, scans: list[Path],
                         side: int) -> list[np.ndarray]:
    """`embed_scan` of each of `scans` by a freshly initialised generator of `preset` (with the
    campaign's `generator` options) built right after torch.manual_seed(`seed`), as
    umat_al.train builds the generator a first round trains from: round 0's embeddings for the
    typicality cold start, which picks before any model is trained.  Image statistics were the
    other candidate; on a 42-scan synthetic library (3 per family, 256²) neither told the
    families apart much better than chance (a scan's nearest neighbour of its own family: 0.07 to
    0.14 for tiny generators of 3 seeds, 0.10 to 0.12 for colour, log contrast, gradient energy
    and 8 log-power bands of the spectrum; chance 0.05), so statistics are not clearly better,
    and the generator's are the kind of embedding the later rounds rank by.  The global torch
    RNG is left as it was.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = build_generator(preset, **generator).eval()
    return [embed_scan(model, io.read_scan(path).rgb, side=side) for path in scans]


def _pca2(x: np.ndarray) -> np.ndarray:
    """(N,D) -> (N,2) principal coordinates, signs fixed (largest loading positive)."""
    if len(x) < 2:
        return np.zeros((len(x), 2))
    x = x - x.mean(axis=0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    vt = vt[:2] * np.sign(vt[:2, [np.argmax(np.abs(v)) for v in vt[:2]]].diagonal())[:, None]
    out = x @ vt.T
    return np.pad(out, ((0, 0), (0, 2 - out.shape[1])))


def embedding(model, everyone, *, side: int, known: dict[str, np.ndarray] | None = None) -> dict[str, Any]:
    """`umat_al.evaluation.embed_scan` of every scan of `everyone` ((code, family, split, path):
    the pool and the test split), reduced to 2-D by PCA.  The vectors in `known` (by code; the
    test materials' from their evaluation) are used as they are: only the other scans are read."""
    known = known or {}
    vecs = [known[code] if code in known else embed_scan(model, io.read_scan(path).rgb, side=side)
            for code, _, _, path in everyone]
    xy = _pca2(np.stack(vecs)) if vecs else np.zeros((0, 2))
    return {"method": "pca", "points": [{"code": c, "family": f, "x": float(x), "y": float(y), "picked": False,
                                         "split": split} for (c, f, split, _), (x, y) in zip(everyone, xy)]}


def pool_means(maps_paths) -> tuple[float, float]:
    """(roughness, specular): the means over measured map stacks (files that
    umat_al.mapio.read_maps reads), each stack weighted equally: the trivial predictor's constants."""
    return stack_means(mapio.read_maps(path).to_array() for path in maps_paths)


def material_rows(model, pairs, *, samples: int, tile: int, overlap: int, seed: int, pixels: int = 0,
                  maps_tiles: tuple[int, int] | None = None,
                  trivial: tuple[float, float] | None = None, embed: bool = False) -> list[dict[str, Any]]:
    """umat_al.evaluation.material_row of each of `pairs` ((code, family, scan, maps)), σ on the
    campaign's pixel grid (`pixels`), the overlaps (σ's and `maps_tiles`') capped at a quarter of
    their tile; with `embed`, each row's "embedding" too (a centre crop of `tile`)."""
    return [material_row(model, code, family, scan, maps, samples=samples, tile=tile, overlap=min(overlap, tile // 4),
                         seed=seed, pixels=pixels, trivial=trivial, embed_side=tile if embed else None,
                         maps_tiles=maps_tiles and (maps_tiles[0], min(maps_tiles[1], maps_tiles[0] // 4)))
            for code, family, scan, maps in pairs]


#: The keys of a round's per-material rows (Round.metrics["per_material"]).
PER_MATERIAL_KEYS = ("code", "family", "l_brdf", "angular_deg", "rough_l1", "spec_l1", "sigma_brdf",
                     "trivial_l_brdf", "trivial_angular_deg")


def test_metrics(model, test, everyone, *, samples: int, tile: int, overlap: int, seed: int,
                 pixels: int = 0, trivial: tuple[float, float] | None = None,
                 maps_tiles: tuple[int, int] | None = None) -> dict[str, Any]:
    """A round's evaluation: `umat_al.evaluation.summarise` of the test split's rows (Table-2
    metrics, L_BRDF, artifact rate, how well σ_BRDF tracks L_BRDF) and the pool's embedding map
    (`everyone`: (code, family, split, scan) of the pool and the test split; the test scans are
    embedded as they are evaluated, not read twice).

    With `trivial` = (roughness, specular) (`pool_means` of the training set), the trivial
    predictor is measured on the same materials: trivial_* keys and skill_* (1 − metric/trivial);
    without it, those are None.  Returns {"test": the summary, "per_material": rows,
    "sparsification": the curves, "embedding": the pool's map}.
    """
    rows = material_rows(model, test, samples=samples, tile=tile, overlap=overlap, seed=seed, pixels=pixels,
                         trivial=trivial, embed=bool(everyone), maps_tiles=maps_tiles)
    summary, curves = summarise(rows)
    known = {r["code"]: r["embedding"] for r in rows if "embedding" in r}
    return {"test": summary, "per_material": [{k: r.get(k) for k in PER_MATERIAL_KEYS} for r in rows],
            "sparsification": curves, "embedding": embedding(model, everyone, side=tile, known=known)}


def calibrate(model, val, per_material: list[dict[str, Any]], *, samples: int, tile: int, overlap: int,
              seed: int, pixels: int = 0, maps_tiles: tuple[int, int] | None = None) -> dict[str, Any]:
    """σ_BRDF read as an expected L_BRDF (umat_al.calibration): fitted on the validation
    carve-out `val` ((code, family, scan, maps), measured pool materials the model did not fit),
    checked on the test split's `per_material` rows.  Returns {"fit": the Calibration as a dict
    or None, "why_not": why there is none, "validation": [{code, sigma_brdf, l_brdf}], "test":
    calibration.reliability on the test split (None without a fit), "sigma_from": how σ_BRDF was
    measured ({samples, tile, overlap}: what `umat-al predict` must use to read it the same way)}."""
    overlap = min(overlap, tile // 4)  # as material_rows caps it: what sigma_from records
    measured = {"sigma_from": {"samples": samples, "tile": tile, "overlap": overlap}}
    rows = material_rows(model, val, samples=samples, tile=tile, overlap=overlap, seed=seed, pixels=pixels,
                         maps_tiles=maps_tiles)
    points = [{"code": r["code"], "sigma_brdf": r["sigma_brdf"], "l_brdf": r["l_brdf"]} for r in rows]
    try:
        cal = calibration.fit([p["sigma_brdf"] for p in points], [p["l_brdf"] for p in points])
    except calibration.CannotCalibrate as e:
        return {"fit": None, "why_not": str(e), "validation": points, "test": None, **measured}
    tested = [r for r in per_material if r.get("sigma_brdf") is not None and r.get("l_brdf") is not None]
    return {"fit": cal.as_dict(), "why_not": None, "validation": points,
            "test": calibration.reliability(cal, [r["sigma_brdf"] for r in tested], [r["l_brdf"] for r in tested]),
            **measured}
