"""The quality experiment: an L1-only baseline against the full model, for the same CPU budget.

    .venv/bin/python bench/quality.py --out /work/quality [--budget-min 20] [--n 280] [--size 256]
                                      [--wall-min 25] [--preset small] [--batch 4] [--patch 64]

1. A synthetic library (`umat-al synth --n N --size S --seed 0`) in OUT/lib{N} (reused if there).
2. The held-out split `umat-al train` uses: per family, 10% of the codes by seeded hash.
3. Two runs on the pool, each trained in chunks of `--chunk` steps (resume between chunks)
   until its training has used `--budget-min` minutes of this process's CPU time (fair on a
   shared machine), or `--wall-min` wall minutes, whichever comes first:
   - baseline: the `preset` generator, per-map L1 only, no augmentation beyond crops;
   - full: the same generator with L_adv (U-Net discriminator + CutMix), style and frequency
     losses and the full augmentation.
4. Both evaluated on the held-out materials (Table-2 metrics, artifact rate, Pearson(σ_BRDF, L_BRDF)).
Results: OUT/quality.json and a markdown table on stdout.  Runs already finished are reused.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import torch

from umat_al.checkpoint import find, load_generator, write_json_atomic
from umat_al.data import holdout_split, read_library
from umat_al.evaluation import evaluate_pairs
from umat_al.metric_names import TABLE2_KEYS
from umat_al.train import TrainConfig, train


def budget_train(pairs, val, out: Path, config: TrainConfig, *, budget_s: float, wall_s: float, chunk: int,
                 log) -> dict:
    """Train in chunks until `budget_s` CPU seconds (or `wall_s` wall seconds) are spent (resumable)."""
    state_file = out.with_suffix(".budget.json")
    state = json.loads(state_file.read_text()) if state_file.exists() else {"cpu_s": 0.0, "wall_s": 0.0}
    ckpt = find(out) if out.exists() else None
    step = ckpt.step if ckpt else 0
    while state["cpu_s"] < budget_s and state["wall_s"] < wall_s:
        c0, w0 = time.process_time(), time.perf_counter()
        result = train(pairs, out, replace(config, steps=step + chunk), val_pairs=val, resume=True,
                       progress=False)
        step = result.step
        state = {"cpu_s": state["cpu_s"] + time.process_time() - c0,
                 "wall_s": state["wall_s"] + time.perf_counter() - w0, "step": step}
        write_json_atomic(state_file, state)
        last = result.history[-1] if result.history else {}
        log(f"{out.name}: step {step}, cpu {state['cpu_s'] / 60:.1f}/{budget_s / 60:.0f} min, "
            f"loss_g {last.get('loss_g', float('nan')):.4f}")
    return state


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--budget-min", type=float, default=15.0, help="CPU minutes of training per model")
    ap.add_argument("--wall-min", type=float, default=25.0, help="cap on wall minutes of training per model")
    ap.add_argument("--n", type=int, default=280)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--patch", type=int, default=64)
    ap.add_argument("--chunk", type=int, default=100, help="steps between budget checks (and validations)")
    ap.add_argument("--samples", type=int, default=20, help="MC-Dropout samples for σ_BRDF")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--holdout", type=float, default=0.1, help="share of each family held out (as train)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    args.out.mkdir(parents=True, exist_ok=True)

    def log(msg: str) -> None:
        print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)

    lib = args.out / f"lib{args.n}"
    if not (lib / "manifest.csv").exists():
        from umat_al.synth import write_library

        log(f"writing {args.n} materials at {args.size}² to {lib}")
        write_library(lib, n=args.n, size=args.size, seed=args.seed)
    pool, held = holdout_split(read_library(lib), fraction=args.holdout, seed=args.seed)
    log(f"{len(pool)} pool materials, {len(held)} held out")
    common = dict(preset=args.preset, batch=args.batch, patch=args.patch, seed=args.seed, val_every=10**9,
                  ckpt_every=args.chunk, log_every=10)
    configs = {"baseline": TrainConfig(baseline=True, **common), "full": TrainConfig(**common)}
    results = {}
    for name, config in configs.items():
        run = args.out / f"run-{name}"
        spent = budget_train(pool, held, run, config, budget_s=60 * args.budget_min,
                             wall_s=60 * args.wall_min, chunk=args.chunk, log=log)
        log(f"{name}: evaluating on {len(held)} held-out materials")
        t0 = time.perf_counter()
        report = evaluate_pairs(load_generator(run), held, samples=args.samples)
        results[name] = {"train": spent, "evaluate_s": time.perf_counter() - t0,
                         **{k: v for k, v in report.items() if k != "per_material"},
                         "per_material": report["per_material"]}
        write_json_atomic(args.out / "quality.json", {"settings": vars(args) | {"out": str(args.out)},
                                                      "held_out": [p.code for p in held], "results": results})
    keys = list(TABLE2_KEYS)
    print("\n| model | steps | CPU min | " + " | ".join(keys) + " | artifact rate | Pearson(σ_BRDF, L_BRDF) |")
    print("|---" * (len(keys) + 5) + "|")
    for name, r in results.items():
        test = r["test"]
        rho = test["pearson_sigma_lbrdf"]
        print(f"| {name} | {r['train']['step']} | {r['train']['cpu_s'] / 60:.1f} | "
              + " | ".join(f"{test[k]:.4f}" for k in keys)
              + f" | {test['artifact_rate']:.3f} | {'n/a' if rho is None else f'{rho:.3f}'} |")


if __name__ == "__main__":
    main()
