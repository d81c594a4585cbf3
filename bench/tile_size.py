"""Does the tile a trained model predicts with change its test accuracy?

    .venv/bin/python bench/tile_size.py --library LIB --run RUN [RUN ...] [--tiles 256:32,128:32,64:16]
                                        [--samples 16 --pixels 4096] [--sigma]

Each RUN is a training run directory (one of bench/learning_curve.py's OUT/LIB/F-seedS, or a
round's `model/` folder); LIB its library, whose test split is the catalog's
(bench/learning_curve.split).  Prints, per run and tile:overlap, the mean test L_BRDF, angular
error and roughness/specular L1 of the deterministic prediction, and the seconds per scan of that
prediction and of a round's σ (MC Dropout with `--samples` on a `--pixels` grid, what scoring
does), with their ratio to the first setting's; then, per setting, the mean over the runs of the
difference to the first setting.  A model trained on 64² crops with GroupNorm (statistics over
the whole input) sees other statistics in a 256² tile than in training.  With `--sigma`, σ_BRDF
(as a round scores it) of every test scan in each setting too, and its Pearson and Spearman
against the material's L_BRDF: whether the tile changes how well σ_BRDF tracks the error.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from learning_curve import split
from umat_al import checkpoint, mapio
from umat_al.data import read_library
from umat_al.infer import predict_tiled
from umat_al.io import read_scan
from umat_al.metrics import sigma_brdf_quality, table2

KEYS = ("l_brdf", "angular_deg", "rough_l1", "spec_l1")
QUALITY = ("pearson_sigma_lbrdf", "spearman_sigma_lbrdf")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, required=True)
    ap.add_argument("--run", type=Path, required=True, nargs="+")
    ap.add_argument("--tiles", default="256:32,128:32,64:16", help="tile:overlap, comma-separated")
    ap.add_argument("--samples", type=int, default=16, help="MC-Dropout samples of the timed σ (a campaign's)")
    ap.add_argument("--pixels", type=int, default=4096, help="σ's pixel grid (a campaign's score_pixels)")
    ap.add_argument("--sigma", action="store_true", help="σ_BRDF of every test scan, and its Pearson with L_BRDF")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    _, test = split(read_library(args.library))
    truth = {p.code: torch.from_numpy(mapio.read_maps(p.maps).to_array()) for p in test}
    scans = {p.code: read_scan(p.scan).rgb for p in test}
    specs = [tuple(int(v) for v in spec.split(":")) for spec in args.tiles.split(",")]
    gains: dict[tuple[int, int], list[np.ndarray]] = {s: [] for s in specs}
    tracking: dict[tuple[int, int], list[np.ndarray]] = {s: [] for s in specs}  # QUALITY per run
    for run in args.run:
        model = checkpoint.load_generator(run)
        print(f"{run}: {len(test)} test materials", flush=True)
        first = None
        for tile, overlap in specs:
            t0 = time.perf_counter()
            rows = [table2(truth[p.code], torch.from_numpy(np.ascontiguousarray(
                predict_tiled(model, scans[p.code], tile=tile, overlap=overlap).maps, dtype=np.float32)))
                for p in test]
            predict_s = (time.perf_counter() - t0) / len(test)
            timed = test if args.sigma else test[:4]
            t0 = time.perf_counter()
            for p, row in zip(timed, rows):
                row["sigma_brdf"] = predict_tiled(model, scans[p.code], tile=tile, overlap=overlap,
                                                  samples=args.samples, seed=0, pixels=args.pixels).sigma_brdf
            sigma_s = (time.perf_counter() - t0) / len(timed)
            quality = sigma_brdf_quality(rows) if args.sigma else {}
            if args.sigma:
                tracking[(tile, overlap)].append(np.array([quality[k] for k in QUALITY]))
            means = np.array([np.mean([r[k] for r in rows]) for k in KEYS])
            first = (means, predict_s, sigma_s) if first is None else first
            gains[(tile, overlap)].append(means - first[0])
            print(f"tile {tile:4d} overlap {overlap:3d}: " + ", ".join(f"{k} {v:.4f}" for k, v in zip(KEYS, means))
                  + "".join(f", {k} {quality[k]:.3f}" for k in QUALITY if args.sigma)
                  + f"; {predict_s:.3f} s/scan ({predict_s / first[1]:.2f}x), σ {sigma_s:.3f} s/scan "
                  f"({sigma_s / first[2]:.2f}x)", flush=True)
    if len(args.run) > 1:
        for (tile, overlap), diffs in gains.items():
            d = np.array(diffs)
            print(f"tile {tile:4d} overlap {overlap:3d} minus the first, mean (min..max) over {len(d)} runs: "
                  + ", ".join(f"{k} {m:+.4f} ({lo:+.4f}..{hi:+.4f})"
                              for k, m, lo, hi in zip(KEYS, d.mean(0), d.min(0), d.max(0))))
            if args.sigma:
                q = np.array(tracking[(tile, overlap)])
                print(f"tile {tile:4d} overlap {overlap:3d}, over {len(q)} runs: "
                      + ", ".join(f"{k} mean {m:.3f} (min {lo:.3f})" for k, m, lo in zip(QUALITY, q.mean(0), q.min(0))))


if __name__ == "__main__":
    main()
