"""Does σ_BRDF track the error better with more MC-Dropout samples?  The same trained models,
the same test split, σ from N samples for several N.

    .venv/bin/python bench/sigma_samples.py --library LIB RUN [RUN ...] [--samples 12,32,64]

RUN: training runs (e.g. the models `bench/learning_curve.py` leaves in
learning-curve/LIB/F-seedS/).  The test split is the catalog's (bench/learning_curve.py's
`split`).  Prints, per run and N, Pearson and Spearman of σ_BRDF against L_BRDF over the test
materials, AUSE and the random ranking's AUSE, top-k capture, and the seconds σ took — all
measured in this run on the same maps (the deterministic prediction does not depend on N).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch

from umat_al import checkpoint, mapio
from umat_al import io as images
from umat_al.data import read_library
from umat_al.infer import predict_tiled
from umat_al.metrics import sigma_brdf_quality, table2

from learning_curve import split


def quality(model, test, *, samples: int, pixels: int, tile: int, overlap: int) -> tuple[dict, float]:
    rows, seconds = [], 0.0
    for p in test:
        scan = images.read_scan(p.scan).rgb
        t0 = time.perf_counter()
        pred = predict_tiled(model, scan, tile=tile, overlap=overlap, samples=samples, seed=0, pixels=pixels)
        seconds += time.perf_counter() - t0
        gt = torch.from_numpy(mapio.read_maps(p.maps).to_array())
        est = torch.from_numpy(np.ascontiguousarray(pred.maps, dtype=np.float32))
        rows.append({"l_brdf": table2(gt, est)["l_brdf"], "sigma_brdf": pred.sigma_brdf})
    return sigma_brdf_quality(rows), seconds


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, required=True)
    ap.add_argument("runs", type=Path, nargs="+")
    ap.add_argument("--samples", default="12,32,64")
    ap.add_argument("--pixels", type=int, default=4096)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    _, test = split(read_library(args.library))
    print(f"{len(test)} test materials, σ on a {args.pixels}-pixel grid, {args.threads} thread(s)")
    for run in args.runs:
        model = checkpoint.load_generator(run)
        for n in (int(v) for v in args.samples.split(",")):
            q, seconds = quality(model, test, samples=n, pixels=args.pixels, tile=256, overlap=32)
            print(f"{run.name:>14} N={n:<3} Pearson {q['pearson_sigma_lbrdf']:+.3f}  Spearman "
                  f"{q['spearman_sigma_lbrdf']:+.3f}  AUSE {q['ause']:.4f} (random {q['ause_random']:.4f})  "
                  f"top-{q['topk_k']} {q['topk_capture']:.2f}  σ {seconds:.1f} s", flush=True)


if __name__ == "__main__":
    main()
