"""How far a model's error on the materials it was fitted on lies below its error on the test split.

    .venv/bin/python bench/train_gap.py --library LIB RUN [RUN ...] [--tile 256] [--overlap 32]

RUN is a training run of `bench/learning_curve.py` (OUT/LIBNAME/F-seedS, beside its F-seedS.json;
`bench/plain_unet.py --fitted` does the same for the plain U-Net).  For each run, the deterministic prediction (one 256² tile, as a
round measures the maps) is scored with the paper's metrics on three groups of the library: the
materials the run fitted, those it held out to choose its checkpoint, and the test split; beside
each group's trivial predictor (flat normals, the measured materials' mean roughness and specular).
An error measured on the fitted materials says how well the model fits, not how well it
generalises: this bench exists to tell the two apart when a number's provenance is unclear.
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

import numpy as np
import torch

from learning_curve import split
from pipelines.evaluation import pool_means
from umat_al import checkpoint, mapio
from umat_al.data import read_library
from umat_al.infer import predict_tiled
from umat_al.io import read_scan
from umat_al.metrics import table2, trivial_maps

KEYS = ("l_brdf", "angular_deg", "rough_l1", "spec_l1")


def scores(model, pairs, level: tuple[float, float], tile: int, overlap: int) -> tuple[dict, dict]:
    """Means over `pairs` of the paper's metrics of the model's deterministic maps, and of the
    trivial predictor's (flat normals, roughness and specular `level`), against the measured maps."""
    got, base = [], []
    for p in pairs:
        truth = torch.from_numpy(mapio.read_maps(p.maps).normalised().to_array())
        with torch.no_grad():
            maps = predict_tiled(model, read_scan(p.scan).rgb, tile=tile, overlap=overlap).maps
        got.append(table2(truth, torch.from_numpy(np.ascontiguousarray(maps, dtype=np.float32))))
        base.append(table2(truth, trivial_maps(truth, *level)))
    return tuple({k: statistics.fmean(r[k] for r in rows) for k in KEYS} for rows in (got, base))


def groups(run: Path, pool, test) -> dict[str, list]:
    """The run's fitted, validation and test materials (its heldout.json; the test split)."""
    try:
        held = json.loads((run / checkpoint.HELDOUT).read_text())
    except (OSError, ValueError) as e:
        raise SystemExit(f"{run}: not a training run (its {checkpoint.HELDOUT} cannot be read: {e})") from None
    by_code = {p.code: p for p in pool}
    codes = {"fitted": held.get("train") or [], "validation": held.get("held_out") or []}
    missing = sorted(c for group in codes.values() for c in group if c not in by_code)
    if missing:
        raise SystemExit(f"{run}: trained on {len(missing)} code(s) that are not in the library's pool "
                         f"({', '.join(missing[:3])}…): another library?")
    return {**{name: [by_code[c] for c in group] for name, group in codes.items()}, "test": test}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, required=True)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--tile", type=int, default=256)
    ap.add_argument("--overlap", type=int, default=32)
    args = ap.parse_args()
    torch.set_num_threads(1)
    pool, test = split(read_library(args.library))
    for run in args.runs:
        parts = groups(run, pool, test)
        model = checkpoint.load_generator(run)
        level = pool_means([p.maps for p in parts["fitted"] + parts["validation"]])  # as the bench's trivial
        print(run)
        for name, members in parts.items():
            if not members:
                continue
            got, base = scores(model, members, level, args.tile, args.overlap)
            print(f"  {name:<10} n={len(members):<4} " + "  ".join(
                f"{k} {got[k]:.4f} (trivial {base[k]:.4f})" for k in KEYS), flush=True)


if __name__ == "__main__":
    main()
