"""Training noise of a round: retrain its frozen training set with other seeds, evaluate each model
on the test split as the round was, and print how far L_BRDF and the angular error move.

    .venv/bin/python bench/seed_noise.py --db CATALOG --campaign NAME --round N --seeds 0 1 2 [--out DIR]

A strategy comparison only means something where the difference between strategies is larger
than this spread: run it on the rounds of two strategies at the same budget (same seeds) and
compare seed by seed.  The campaign's own settings are used (preset, steps, training settings,
MC samples, pixel grid); the round is only read.  Models go to OUT/NAME-rN-seedS (default
OUT: ./seed-noise); a model already trained there is reused.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch
from sqlalchemy import select

from catalog.db import open_catalog
from catalog.models import Campaign, Material
from pipelines.evaluation import test_metrics
from pipelines.jobs import test_split
from pipelines.recipe import round_training, setting
from pipelines.workspace import link_measurement, link_scan, round_dir
from umat_al import checkpoint
from umat_al.data import Pair
from umat_al.train import train


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--db", required=True)
    ap.add_argument("--campaign", required=True)
    ap.add_argument("--round", type=int, required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--out", type=Path, default=Path("seed-noise"))
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    folder = args.out / "data"
    with open_catalog(args.db) as cat, cat.session() as s:
        camp = s.scalar(select(Campaign).where(Campaign.name == args.campaign))
        if camp is None:
            raise SystemExit(f"{args.db}: no campaign {args.campaign!r}")
        frozen = round_dir(cat, camp.name, args.round) / "data" / "train.json"
        codes = json.loads(frozen.read_text())["codes"]  # the round's training set, as it trained
        pairs = [Pair(m.code, m.family.name, link_scan(cat, m.scans[0], m.code, folder),
                      link_measurement(cat, m.measurements[0], m.code, folder))
                 for m in s.scalars(select(Material).where(Material.code.in_(codes)).order_by(Material.code))]
        _, test = test_split(cat, s, folder)
        runs = {seed: round_training(camp, pairs, seed=seed) for seed in args.seeds}
        samples, tile, overlap, pixels = (setting(camp, k) for k in ("samples", "tile", "overlap", "score_pixels"))
        preset, steps, camp_seed = camp.preset, camp.steps, camp.seed
    print(f"{args.campaign} round {args.round}: {len(pairs)} training materials, {len(test)} test materials, "
          f"preset {preset}, {steps} steps, {torch.get_num_threads()} thread(s)", flush=True)
    rows = []
    for seed in args.seeds:
        run = args.out / f"{args.campaign}-r{args.round}-seed{seed}"
        t0 = time.perf_counter()
        fit, val, config = runs[seed]
        train(fit, run, config, val_pairs=val, resume=True, progress=False)
        metrics = test_metrics(checkpoint.load_generator(run), test, [], samples=samples, tile=tile, overlap=overlap,
                               seed=camp_seed, pixels=pixels)["test"]
        rows.append(metrics)
        print(f"  seed {seed}: L_BRDF {metrics['l_brdf']:.4f}, angular {metrics['angular_deg']:.2f}° "
              f"({time.perf_counter() - t0:.0f} s)", flush=True)
    for key in ("l_brdf", "angular_deg"):
        vals = [r[key] for r in rows]
        sd = statistics.stdev(vals) if len(vals) > 1 else float("nan")
        print(f"  {key}: mean {statistics.mean(vals):.4f}, sd {sd:.4f}, range {max(vals) - min(vals):.4f} "
              f"over {len(vals)} seeds")


if __name__ == "__main__":
    main()
