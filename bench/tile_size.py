"""Does the tile a trained model predicts with change its test accuracy?

    .venv/bin/python bench/tile_size.py --library LIB --run RUN [--tiles 256:32,128:32,64:16]

RUN is a training run directory (e.g. one of bench/learning_curve.py's OUT/LIB/F-seedS);
LIB its library, whose test split is the catalog's (bench/learning_curve.split).  Prints, per
tile:overlap, the mean test L_BRDF, angular error and roughness/specular L1 of the deterministic
prediction.  A model trained on 64² crops with GroupNorm (statistics over the whole input) sees
other statistics in a 256² tile than in training.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch

from learning_curve import split
from umat_al import checkpoint, mapio
from umat_al.data import read_library
from umat_al.infer import predict_tiled
from umat_al.io import read_scan
from umat_al.metrics import table2

KEYS = ("l_brdf", "angular_deg", "rough_l1", "spec_l1")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, required=True)
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--tiles", default="256:32,128:32,64:16", help="tile:overlap, comma-separated")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    _, test = split(read_library(args.library))
    model = checkpoint.load_generator(args.run)
    truth = {p.code: torch.from_numpy(mapio.read_maps(p.maps).to_array()) for p in test}
    print(f"{args.run}: {len(test)} test materials")
    for spec in args.tiles.split(","):
        tile, overlap = (int(v) for v in spec.split(":"))
        rows = [table2(truth[p.code], torch.from_numpy(np.ascontiguousarray(
            predict_tiled(model, read_scan(p.scan).rgb, tile=tile, overlap=overlap).maps, dtype=np.float32)))
            for p in test]
        print(f"tile {tile:4d} overlap {overlap:3d}: " + ", ".join(f"{k} {np.mean([r[k] for r in rows]):.4f}"
                                                               for k in KEYS), flush=True)


if __name__ == "__main__":
    main()
