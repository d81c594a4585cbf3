"""Tiled prediction of a 4096×4096 scan with the `paper` preset: seconds and peak memory.

    .venv/bin/python bench/bench_tiled.py [--size 4096] [--preset paper] [--tile 512] [--overlap 64]
                                          [--batch 1] [--samples 0] [--pixels N] [--model RUN_DIR] [--threads N]
    .venv/bin/python bench/bench_tiled.py --size 1024 --preset tiny --tile 256 --overlap 32 --samples 12 \
                                          --pixels 4096 --compare

`--pixels N` takes σ from a stratified grid of N pixels over the scan (predict_tiled `pixels=`,
what pool scoring uses).  `--compare` runs three predictions, each in its own subprocess (the
plain forward, σ at every pixel, σ on the N-pixel grid), and prints each one's time over the
forward's, all measured in this run.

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
                         batch=args.batch, pixels=args.pixels)
    seconds = time.perf_counter() - t1
    peak_kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    assert pred.maps.shape == (5, args.size, args.size) and np.isfinite(pred.maps).all()
    return {"size": args.size, "preset": args.preset if not args.model else args.model, "tile": args.tile,
            "overlap": args.overlap, "batch": args.batch, "samples": args.samples, "pixels": args.pixels, "threads": torch.get_num_threads(),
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
    ap.add_argument("--pixels", type=int, default=None, help="sigma on a stratified grid of this many pixels")
    ap.add_argument("--compare", action="store_true", help="forward vs sigma at every pixel vs on --pixels")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    ap.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(child(args)))
        return
    if not args.compare:
        report(run_child(sys.argv[1:]))
        return
    if not (args.samples and args.pixels):
        ap.error("--compare needs --samples and --pixels")
    base = [a for a in sys.argv[1:] if a != "--compare"]
    runs = {"forward": run_child(base + ["--samples", "0"]), "sigma, every pixel": run_child(_without(base, "--pixels")),
            f"sigma, {args.pixels}-pixel grid": run_child(base)}
    for label, r in runs.items():
        report(r)
    forward = runs["forward"]["seconds"]
    print("  " + "; ".join(f"{label} / forward = {r['seconds'] / forward:.2f}x" for label, r in runs.items()
                           if label != "forward"))


def _without(argv: list[str], flag: str) -> list[str]:
    """argv less `flag` and its value."""
    out, skip = [], False
    for a in argv:
        if skip:
            skip = False
        elif a == flag:
            skip = True
        elif not a.startswith(flag + "="):
            out.append(a)
    return out


def run_child(argv: list[str]) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", *argv], check=True, capture_output=True, text=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def report(r: dict) -> None:
    verdict = "meets" if r["peak_rss_gb"] < GOAL_GB else "MISSES"
    print(f"tiled prediction {r['size']}x{r['size']}, preset {r['preset']}, tile {r['tile']} overlap {r['overlap']}, "
          f"batch {r['batch']}, samples {r['samples']}, pixels {(r['pixels'] or 'all') if r['samples'] else '-'}, {r['threads']} threads: "
          f"{r['tiles']} tiles in {r['seconds']:.1f} s; peak RSS {r['peak_rss_gb']:.2f} GB ({verdict} the "
          f"< {GOAL_GB:g} GB goal; {r['rss_before_predict_gb']:.2f} GB before predicting)", flush=True)

if __name__ == "__main__":
    main()
