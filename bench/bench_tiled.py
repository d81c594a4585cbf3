"""Tiled prediction of a 4096×4096 scan with the `paper` preset: seconds and peak memory.

    .venv/bin/python bench/bench_tiled.py [--size 4096] [--preset paper] [--tile 512] [--overlap 64]
                                          [--batch 1] [--samples 0] [--model RUN_DIR] [--threads N]

The prediction runs in a fresh subprocess so its peak RSS (resource.getrusage ru_maxrss) counts
only the model, the scan and the tiler - not this script.  The goal is < 3 GB.  Without
--model the generator has random weights (the cost does not depend on them).  The scan is a
seeded random texture; building it is timed apart from the prediction.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

GOAL_GB = 3.0


def child(args: argparse.Namespace) -> dict:
    import numpy as np
    import torch

    from umat_al.infer import predict_tiled

    if args.threads:
        torch.set_num_threads(args.threads)
    t0 = time.perf_counter()
    rng = np.random.default_rng(0)
    yy, xx = np.mgrid[0:args.size, 0:args.size].astype(np.float32)
    base = 0.5 + 0.25 * np.sin(xx * 0.7) * np.cos(yy * 0.45)
    scan = np.clip(np.stack([base, base * 0.8, base * 0.6]) + rng.normal(0, 0.02, (3, args.size, args.size)),
                   0, 1).astype(np.float32)
    del yy, xx, base
    make_s = time.perf_counter() - t0
    if args.model:
        from umat_al.checkpoint import load_generator

        model = load_generator(args.model)
    else:
        from umat_al.model import build_generator

        torch.manual_seed(0)
        model = build_generator(args.preset).eval()
    rss_before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t1 = time.perf_counter()
    pred = predict_tiled(model, scan, tile=args.tile, overlap=args.overlap, samples=args.samples,
                         batch=args.batch)
    seconds = time.perf_counter() - t1
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert pred.maps.shape == (5, args.size, args.size) and np.isfinite(pred.maps).all()
    return {"size": args.size, "preset": args.preset if not args.model else args.model, "tile": args.tile,
            "overlap": args.overlap, "batch": args.batch, "samples": args.samples, "threads": torch.get_num_threads(),
            "tiles": int(pred.timings["tiles"]), "seconds": seconds, "make_scan_s": make_s,
            "peak_rss_gb": peak_kb * 1024 / 1e9, "rss_before_predict_gb": rss_before * 1024 / 1e9}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=int, default=4096)
    ap.add_argument("--preset", default="paper")
    ap.add_argument("--model", default=None, help="a training run directory instead of random weights")
    ap.add_argument("--tile", type=int, default=512)
    ap.add_argument("--overlap", type=int, default=64)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--samples", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args)))
        return
    cmd = [sys.executable, __file__, "--child", *sys.argv[1:]]
    out = subprocess.run(cmd, check=True, capture_output=True, text=True)
    r = json.loads(out.stdout.strip().splitlines()[-1])
    verdict = "meets" if r["peak_rss_gb"] < GOAL_GB else "MISSES"
    print(f"tiled prediction {r['size']}x{r['size']}, preset {r['preset']}, tile {r['tile']} overlap {r['overlap']}, "
          f"batch {r['batch']}, samples {r['samples']}, {r['threads']} threads: {r['tiles']} tiles in "
          f"{r['seconds']:.1f} s; peak RSS {r['peak_rss_gb']:.2f} GB ({verdict} the < {GOAL_GB:g} GB goal; "
          f"{r['rss_before_predict_gb']:.2f} GB before predicting)")


if __name__ == "__main__":
    main()
