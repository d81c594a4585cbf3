"""Training-step cost of the round recipe: an L1-only step against the sharpening phase's steps.

    .venv/bin/python bench/bench_train_step.py [--presets tiny small] [--steps 4] [--batch 16]
        [--patch 64] [--d-every 5] [--d-batch 8] [--threads N]

Per preset, in the layout training uses (`train.MEMORY_FORMAT`), alternating so that load that
comes and goes hits every variant, the mean seconds of `umat_al.train.train_step` for
- L1: the per-map L1 terms only (the recipe's warm-up, `l1_warmup`);
- L1+render: with the rendered L_BRDF term too, on the recipe's drawn pairs (a round's step,
  `pipelines.recipe.ROUND_TRAIN`);
- sharpen: every loss, the discriminator stepped on one step in `--d-every` and shown `--d-batch`
  of the batch (the recipe's last phase; the mean over a whole cycle of d-every steps);
- full: every loss and a D step on every step, on the whole batch (the paper's step);
and the ratios sharpen / L1 (goal ≤ 1.5), full / L1 and L1+render / L1, all measured in this run.  Inputs are
random patches with unit normals: a step's time does not depend on the pixels.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import torch

from pipelines.recipe import ROUND_TRAIN
from umat_al.losses import LossConfig
from umat_al.model import build_discriminator, build_generator, describe
from umat_al.train import MEMORY_FORMAT, train_step


def batch(b: int, side: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, 3, side, side, generator=g)
    n = torch.randn(b, 3, side, side, generator=g)
    n[:, 2] = n[:, 2].abs() + 0.5
    y = torch.cat([n / n.norm(dim=1, keepdim=True), torch.rand(b, 2, side, side, generator=g)], dim=1)
    return x.contiguous(memory_format=MEMORY_FORMAT), y.contiguous(memory_format=MEMORY_FORMAT)


def cycle_seconds(preset: str, *, b: int, side: int, cycles: int, d_every: int | None,
                  render: float = 0.0, d_batch: int = 0) -> tuple[str, list[float]]:
    """Seconds per step, averaged over cycles of `d_every` steps (D on the first, on `d_batch`
    of the batch); None: L1 only (with the rendered L_BRDF term at weight `render`)."""
    torch.manual_seed(0)
    G = build_generator(preset).train().to(memory_format=MEMORY_FORMAT)
    D = build_discriminator(preset).train().to(memory_format=MEMORY_FORMAT)
    opt_g = torch.optim.AdamW(G.parameters(), lr=2e-4)
    opt_d = torch.optim.AdamW(D.parameters(), lr=2e-4)
    full = LossConfig(render=render, render_pairs=ROUND_TRAIN["losses"]["render_pairs"], d_batch=d_batch)
    l1 = dataclasses.replace(full, adv=0.0, style=0.0, freq=0.0)
    rng = torch.Generator().manual_seed(0)
    x, y = batch(b, side)
    period = d_every or 1
    fill = torch.utils.deterministic.fill_uninitialized_memory
    torch.utils.deterministic.fill_uninitialized_memory = False  # as train() runs
    times = []
    try:
        for c in range(cycles + 1):
            t0 = time.perf_counter()
            for i in range(period):
                with_d = d_every is not None and i == 0
                train_step(G, D if with_d else None, opt_g, opt_d if with_d else None, x, y,
                           losses=full if with_d else (l1 if d_every is None else dataclasses.replace(full, adv=0.0)),
                           generator=rng)
            if c:  # the first cycle is a warm-up
                times.append((time.perf_counter() - t0) / period)
    finally:
        torch.utils.deterministic.fill_uninitialized_memory = fill
    return describe(G), times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "small"])
    ap.add_argument("--steps", type=int, default=4, help="timed cycles per variant and pass (after 1 warm-up)")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--patch", type=int, default=64)
    ap.add_argument("--d-every", type=int, default=ROUND_TRAIN["d_every"], help="default: the round recipe's")
    ap.add_argument("--d-batch", type=int, default=ROUND_TRAIN["losses"].get("d_batch", 0),
                    help="batch elements the D sees in the sharpening phase (0: all; default: the recipe's)")
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"train step, batch {args.batch} of {args.patch}² patches, {torch.get_num_threads()} torch threads, "
          f"D every {args.d_every} steps on {args.d_batch or args.batch} of the batch in the sharpening phase")
    variants = {"L1": (None, 0.0, 0), "L1+render": (None, 1.0, 0), "sharpen": (args.d_every, 0.0, args.d_batch),
                "full": (1, 0.0, 0)}
    for preset in args.presets:
        runs: dict[str, list[float]] = {k: [] for k in variants}
        size = ""
        for _ in range(2):
            for name, (d_every, render, d_batch) in variants.items():
                size, times = cycle_seconds(preset, b=args.batch, side=args.patch, cycles=args.steps, d_every=d_every,
                                            render=render, d_batch=d_batch)
                runs[name] += times
        mean = {k: sum(v) / len(v) for k, v in runs.items()}
        for name in variants:
            print(f"{preset:>6} {name:>9}: mean {mean[name]:7.3f} s/step, min {min(runs[name]):7.3f} s  ({size})",
                  flush=True)
        print(f"{preset:>6}: sharpen / L1 = {mean['sharpen'] / mean['L1']:.2f}x, full / L1 = "
              f"{mean['full'] / mean['L1']:.2f}x, L1+render / L1 = {mean['L1+render'] / mean['L1']:.2f}x", flush=True)


if __name__ == "__main__":
    main()
