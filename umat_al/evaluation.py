"""Measuring a trained generator on measured materials: one row per material, one vocabulary.

`material_row` predicts one material (tiled, MC-Dropout σ on a pixel grid where `pixels` is
given) and measures it against its measured maps: the Table-2 metrics under
`umat_al.metric_names.TABLE2_KEYS` (the names every output uses: `umat-al evaluate`, Round.metrics,
report.json, the experiment), the trivial predictor's (flat normals, given roughness and
specular) under trivial_*, the artifact flag and σ.  `summarise` turns rows into the one summary
every output holds (`umat-al evaluate`'s "test", a round's Round.metrics["test"]);
`evaluate_pairs` is `umat-al evaluate`, `pipelines.evaluation.test_metrics` a round's.
`held_out_pairs` and `trivial_levels` read what a training run held out and trained on.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch

from umat_al import io, mapio
from umat_al.checkpoint import HELDOUT
from umat_al.errors import UmatError
from umat_al.infer import predict_tiled
from umat_al.metric_names import SKILL_LABELS, TABLE2_KEYS, TRIVIAL_KEYS
from umat_al.metrics import artifacts, sigma_brdf_quality, skill, stack_means, table2, trivial_maps

def held_out_pairs(pairs: list, run_dir, *, codes_file=None) -> list:
    """The pairs a run may be evaluated on: its held-out codes (or those of `codes_file`)."""
    path = Path(run_dir) / HELDOUT
    try:
        record = json.loads(path.read_text())
        held, trained = record["held_out"], set(record["train"])
    except (OSError, ValueError, KeyError) as e:
        raise UmatError(f"{path}: cannot read the run's held-out codes ({e}); was {run_dir} made by "
                        f"`umat-al train`?") from None
    if codes_file is not None:
        held = [c.strip() for c in Path(codes_file).read_text().splitlines()
                if c.strip() and not c.lstrip().startswith("#")]
    leaked = sorted(set(held) & trained)
    if leaked:
        raise UmatError(f"refusing to evaluate on {len(leaked)} code(s) the model was trained on: "
                        f"{', '.join(leaked[:10])}{' …' if len(leaked) > 10 else ''}")
    by_code = {p.code: p for p in pairs}
    absent = [c for c in held if c not in by_code]
    if absent:
        raise UmatError(f"{len(absent)} held-out code(s) are not in the library: {', '.join(absent[:10])}")
    if not held:
        raise UmatError(f"{run_dir} has no held-out codes to evaluate; pass --codes-file")
    return [by_code[c] for c in held]


def trivial_levels(pairs: list, run_dir) -> tuple[float, float] | None:
    """The trivial predictor's (roughness, specular) for a run: the means, over those of the
    library `pairs` it was trained on (heldout.json's "train" codes), of each material's measured
    maps; None when the library holds none of them (a run evaluated on another library)."""
    path = Path(run_dir) / HELDOUT
    try:
        trained = set(json.loads(path.read_text())["train"])
    except (OSError, ValueError, KeyError) as e:
        raise UmatError(f"{path}: cannot read the run's training codes ({e}); was {run_dir} made by "
                        f"`umat-al train`?") from None
    maps = [p.maps for p in pairs if p.code in trained]
    return stack_means(mapio.read_maps(m).to_array() for m in maps) if maps else None


def material_row(model: torch.nn.Module, code: str, family: str, scan_path, maps_path, *, samples: int,
                 tile: int, overlap: int, seed: int = 0, pixels: int | None = None,
                 trivial: tuple[float, float] | None = None, embed_side: int | None = None,
                 maps_tiles: tuple[int, int] | None = None) -> dict[str, Any]:
    """One material measured: code, family, TABLE2_KEYS, trivial_{TABLE2_KEYS} (None without
    `trivial` = (roughness, specular)), artifact, sigma_brdf and sigma_{map} (None without σ).
    With `embed_side`, also "embedding": `embed_scan` of the scan already read.  σ is predicted in
    `tile`/`overlap` tiles; the maps measured too, unless `maps_tiles` = (tile, overlap) differs:
    then they come from a deterministic prediction in those tiles."""
    scan = io.read_scan(scan_path)
    stack = mapio.read_maps(maps_path)
    mapio.check_same_size(scan, stack, source=f"{code} ({Path(scan_path).name}, {Path(maps_path).name})")
    gt = torch.from_numpy(np.ascontiguousarray(stack.validate(str(maps_path)).normalised().to_array()))
    pred = predict_tiled(model, scan.rgb, tile=tile, overlap=overlap, samples=samples, seed=seed,
                         pixels=pixels or None)
    maps = pred.maps  # the deterministic prediction
    if maps_tiles is not None and tuple(maps_tiles) != (tile, overlap):
        maps = predict_tiled(model, scan.rgb, tile=maps_tiles[0], overlap=maps_tiles[1]).maps
    est = torch.from_numpy(np.ascontiguousarray(maps, dtype=np.float32))
    flat = table2(gt, trivial_maps(gt, *trivial)) if trivial is not None else dict.fromkeys(TABLE2_KEYS)
    row = {"code": code, "family": family, **table2(gt, est), **{f"trivial_{k}": v for k, v in flat.items()},
           "artifact": bool(artifacts(torch.from_numpy(np.ascontiguousarray(scan.rgb, dtype=np.float32)), est,
                                      ppi=scan.ppi)["artifact"]),
           "sigma_brdf": pred.sigma_brdf, **{f"sigma_{k}": v for k, v in (pred.sigma_means or {}).items()}}
    if embed_side is not None:
        row["embedding"] = embed_scan(model, scan.rgb, side=embed_side)
    return row


@contextmanager
def recorded_embeddings(model: torch.nn.Module) -> Iterator[list[np.ndarray]]:
    """While open, `Generator.embed`'s vector (the bottleneck features' global average, (D,)
    float64) of every image the generator's encoder is run on, in order: a scan's embedding
    from the forward passes its σ makes anyway (MC Dropout runs the encoder once per tile), at no
    extra pass.  Yields the list they fill; a model with no `encoder` fills nothing."""
    seen: list[np.ndarray] = []
    encoder = getattr(model, "encoder", None)
    if not isinstance(encoder, torch.nn.Module):
        yield seen
        return
    handle = encoder.register_forward_hook(
        lambda module, inputs, output: seen.extend(output[1].detach().mean(dim=(-2, -1)).double().cpu().numpy()))
    try:
        yield seen
    finally:
        handle.remove()


def embed_scan(model: torch.nn.Module, rgb: np.ndarray, *, side: int) -> np.ndarray:
    """Generator.embed of the centre crop of `side` of a (3,H,W) scan: the material's feature vector."""
    h, w = rgb.shape[1:]
    t, l = max(0, (h - side) // 2), max(0, (w - side) // 2)
    crop = torch.from_numpy(np.ascontiguousarray(rgb[:, t:t + side, l:l + side], dtype=np.float32))[None]
    with torch.inference_mode():
        return model.embed(crop)[0].double().numpy()


def _mean(values: list) -> float | None:
    values = [v for v in values if v is not None]
    return float(np.nanmean(values)) if values else None


def summarise(rows: list[dict[str, Any]]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(summary, sparsification curves) of `material_row` rows: the means of TABLE2_KEYS, the
    artifact rate, trivial_{TRIVIAL_KEYS} (None where the rows have no trivial predictor),
    skill_{SKILL_LABELS} (1 − metric/trivial) and how well σ_BRDF tracks L_BRDF
    (umat_al.metrics.sigma_brdf_quality: Pearson, Spearman, AUSE, top-k capture).  The one
    summary of every output: `umat-al evaluate`'s "test", Round.metrics["test"]."""
    summary: dict[str, Any] = {k: _mean([r[k] for r in rows]) for k in TABLE2_KEYS}
    summary["artifact_rate"] = _mean([float(r["artifact"]) for r in rows])
    summary.update({f"trivial_{k}": _mean([r[f"trivial_{k}"] for r in rows]) for k in TRIVIAL_KEYS})
    summary.update({f"skill_{k}": skill(summary[k], summary[f"trivial_{k}"]) for k in SKILL_LABELS})
    quality = sigma_brdf_quality(rows)
    curves = quality.pop("sparsification")
    return {**summary, **quality}, curves


def evaluate_pairs(model: torch.nn.Module, pairs: list, *, samples: int = 20, tile: int = 512,
                   overlap: int = 64, seed: int = 0, trivial: tuple[float, float] | None = None,
                   progress: Callable[[int, int, dict], None] | None = None) -> dict:
    """`umat-al evaluate`: `material_row` of every pair (umat_al.data.Pair) and their `summarise`.

    Returns {"n", "samples", "tile", "overlap", "test": the summary, "trivial_levels": {"roughness", "specular"}
    (the trivial predictor's constants, `trivial_levels`; None without them, and then the
    trivial_* and skill_* are None), "sparsification": the curves, "per_material": the rows}.
    `progress(done, total, row)` is called after each material."""
    if not pairs:
        raise UmatError("nothing to evaluate: the list of materials is empty")
    rows = []
    for i, pair in enumerate(pairs):
        rows.append(material_row(model, pair.code, pair.family, pair.scan, pair.maps, samples=samples, tile=tile,
                                 overlap=overlap, seed=seed, trivial=trivial))
        if progress is not None:
            progress(i + 1, len(pairs), rows[-1])
    summary, curves = summarise(rows)
    return {"n": len(rows), "samples": samples, "tile": tile, "overlap": overlap, "test": summary,
            "trivial_levels": dict(zip(("roughness", "specular"), trivial or (None, None))),
            "sparsification": curves, "per_material": rows}
