"""How fine a normal map's detail has to be recovered to reach an angular error.

    .venv/bin/python bench/normal_detail.py --library LIB [--run RUN ...] [--blur 0.5,1,1.5,2,3,4]

On LIB's test split (the catalog's, bench/learning_curve.split), the mean angular error against
the measured normals of predictors that know the truth but lose part of it:
- `flat`: (0, 0, 1) everywhere (the trivial predictor);
- `blur S`: the true normals blurred by a Gaussian of S px (and renormalised): everything coarser
  than ~S px right, nothing finer;
- `no n_x`, `no n_y`: the true normals with that component set to 0 (renormalised).
Then for each RUN (a training run directory, or a round's `model/`): its deterministic prediction
(in one tile of the whole scan), the same with the true n_x or n_y put in (how much of its error
each component carries), and its error against the blurred truths (at which scale it is right).
A model whose error is below `blur S`'s recovers detail finer than S px.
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
from umat_al.metrics import angular_error_deg
from umat_al.synth.heightfields import blur


def blurred(normals: np.ndarray, sigma: float) -> np.ndarray:
    b = np.stack([blur(c, sigma) for c in normals])
    return b / np.linalg.norm(b, axis=0, keepdims=True)


def without(normals: np.ndarray, axis: int) -> np.ndarray:
    n = normals.copy()
    n[axis] = 0.0
    return n / np.linalg.norm(n, axis=0, keepdims=True)


def angle(a: np.ndarray, b: np.ndarray) -> float:
    return angular_error_deg(torch.from_numpy(np.ascontiguousarray(a)), torch.from_numpy(np.ascontiguousarray(b)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, required=True)
    ap.add_argument("--run", type=Path, nargs="*", default=[])
    ap.add_argument("--blur", default="0.5,1,1.5,2,3,4", help="Gaussian sigmas in px, comma-separated")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    sigmas = [float(s) for s in args.blur.split(",")]
    _, test = split(read_library(args.library))
    truth = {p.code: mapio.read_maps(p.maps).normals.astype(np.float32) for p in test}
    soft = {s: {c: blurred(n, s) for c, n in truth.items()} for s in sigmas}

    def mean(f) -> float:
        return float(np.mean([f(code, n) for code, n in truth.items()]))

    print(f"{args.library}: {len(test)} test materials; mean angular error (degrees) against the truth")
    print(f"  flat normals          {mean(lambda c, n: angle(n, without(without(n, 0), 1))):6.2f}")
    for s in sigmas:
        print(f"  truth blurred {s:3g} px  {mean(lambda c, n: angle(n, soft[s][c])):6.2f}")
    print(f"  truth, no n_x         {mean(lambda c, n: angle(n, without(n, 0))):6.2f}")
    print(f"  truth, no n_y         {mean(lambda c, n: angle(n, without(n, 1))):6.2f}")
    for run in args.run:
        model = checkpoint.load_generator(run)
        scans = {p.code: read_scan(p.scan).rgb for p in test}
        pred = {c: predict_tiled(model, scans[c], tile=max(scans[c].shape[1:])).maps[:3] for c in truth}

        def put(c: str, n: np.ndarray, axis: int) -> np.ndarray:
            p = pred[c].copy()
            p[axis] = n[axis]
            return p

        print(f"{run}:")
        print(f"  prediction            {mean(lambda c, n: angle(n, pred[c])):6.2f}")
        print(f"  with the true n_x     {mean(lambda c, n: angle(n, put(c, n, 0))):6.2f}")
        print(f"  with the true n_y     {mean(lambda c, n: angle(n, put(c, n, 1))):6.2f}")
        for s in sigmas:
            print(f"  against truth blurred {s:3g} px  {mean(lambda c, n: angle(soft[s][c], pred[c])):6.2f}")


if __name__ == "__main__":
    main()
