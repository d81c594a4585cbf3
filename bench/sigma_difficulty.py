"""Is a material's error its model's uncertainty or its own difficulty?

    .venv/bin/python bench/sigma_difficulty.py --library LIB ROUND [ROUND ...] [--drop CODE]

Each ROUND is a round's folder (`…/round-N`, holding report.json and model/) of a campaign on
library LIB.  Over the round's test rows (its report's per-material L_BRDF, σ_BRDF and trivial
L_BRDF) prints, per round and as the mean over rounds:
- Pearson(σ_BRDF, L_BRDF) and Spearman: what the strategy ranks by, against the error;
- Pearson(trivial L_BRDF, L_BRDF): how much of the model's error is the material's own
  difficulty (the trivial predictor's error on it: how far it lies from the pool's mean material);
- d = L_BRDF(prediction, the trivial maps): the same distance read off the model's prediction,
  which needs no measurement; Pearson(d, trivial L_BRDF) says whether the model knows how unusual a
  material is, Pearson(d, L_BRDF) whether d would track the error;
- σ_BRDF + log d: log L_BRDF regressed on both (2-fold over the test rows, so each row is
  predicted by a fit it was not in), its Pearson against L_BRDF beside σ_BRDF's.
With `--drop CODE`, the mean test L_BRDF of each round with and without that material too (one
scan far off the others decides Pearson and lifts the mean).  The maps are predicted in the tiles
the round measured σ_BRDF in (its model/calibration.json), else `--tile`/`--overlap`.  The trivial
maps here use the pool's mean roughness and specular (all non-test materials of LIB).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from scipy.stats import pearsonr, spearmanr

from umat_al import mapio
from umat_al.calibration import load
from umat_al.checkpoint import CALIBRATION, load_generator
from umat_al.data import read_library
from umat_al.infer import predict_tiled
from umat_al.io import read_scan
from umat_al.metrics import stack_means, table2, trivial_maps

COLUMNS = ("P(σ,L)", "S(σ,L)", "P(triv,L)", "P(d,triv)", "P(d,L)", "P(σ+log d,L)")


def two_fold(sigma: np.ndarray, d: np.ndarray, l_brdf: np.ndarray) -> np.ndarray:
    """log L_BRDF predicted from [1, σ_BRDF, log d] by least squares fitted on the other half."""
    x = np.c_[np.ones(len(sigma)), sigma, np.log(d)]
    out = np.empty(len(sigma))
    for half in (np.arange(len(sigma)) % 2 == 0, np.arange(len(sigma)) % 2 == 1):
        beta = np.linalg.lstsq(x[~half], np.log(l_brdf[~half]), rcond=None)[0]
        out[half] = x[half] @ beta
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, required=True)
    ap.add_argument("rounds", type=Path, nargs="+")
    ap.add_argument("--tile", type=int, default=256)
    ap.add_argument("--overlap", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--drop", help="a test code: the mean L_BRDF without it too")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    library = {p.code: p for p in read_library(args.library)}
    reports = {r: json.loads((r / "report.json").read_text())["metrics"]["per_material"] for r in args.rounds}
    test = {row["code"] for rows in reports.values() for row in rows}
    levels = stack_means(mapio.read_maps(p.maps).to_array() for code, p in library.items() if code not in test)
    print(f"{len(args.rounds)} rounds, {len(test)} test materials; the pool's mean roughness {levels[0]:.3f}, "
          f"specular {levels[1]:.3f}")
    columns = COLUMNS + (("L_BRDF", f"w/o {args.drop}") if args.drop else ())
    print(f"{'round':<40} " + " ".join(f"{c:>12}" for c in columns))
    table = []
    for folder, rows in reports.items():
        model = load_generator(folder / "model")
        tiles = load(folder / "model" / CALIBRATION)[1] or {"tile": args.tile, "overlap": args.overlap}
        d = []
        for row in rows:
            scan = read_scan(library[row["code"]].scan)
            est = torch.from_numpy(np.ascontiguousarray(
                predict_tiled(model, scan.rgb, tile=tiles["tile"], overlap=tiles["overlap"]).maps, dtype=np.float32))
            d.append(float(table2(est, trivial_maps(est, *levels))["l_brdf"]))
        d = np.array(d)
        l_brdf, sigma, trivial = (np.array([row[k] for row in rows]) for k in ("l_brdf", "sigma_brdf", "trivial_l_brdf"))
        values = [pearsonr(sigma, l_brdf)[0], spearmanr(sigma, l_brdf)[0], pearsonr(trivial, l_brdf)[0],
                  pearsonr(d, trivial)[0], pearsonr(d, l_brdf)[0], pearsonr(two_fold(sigma, d, l_brdf), l_brdf)[0]]
        if args.drop:
            values += [l_brdf.mean(), np.mean([row["l_brdf"] for row in rows if row["code"] != args.drop])]
        table.append(values)
        print(f"{'/'.join(folder.parts[-2:]):<40} " + " ".join(f"{v:>+12.4f}" if i >= len(COLUMNS) else f"{v:>+12.2f}"
                                                               for i, v in enumerate(values)), flush=True)
    a = np.array(table)
    for name, row in (("mean", a.mean(0)), ("min", a.min(0)), ("max", a.max(0))):
        print(f"{name:<40} " + " ".join(f"{v:>+12.2f}" for v in row[:len(COLUMNS)]))


if __name__ == "__main__":
    main()
