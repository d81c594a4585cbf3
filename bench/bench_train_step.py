"""Training-step time per preset: one G+D step (full L_G and L_D) on a batch of 8 random 128² patches.

    .venv/bin/python bench/bench_train_step.py [--presets tiny small paper] [--steps 3] [--threads N]

Prints, per preset, the generator's size and the mean / min seconds of `umat_al.train.train_step`
after one warm-up step, in the layout training uses (`train.MEMORY_FORMAT`, channels-last) and
in plain contiguous layout, alternating, with the ratio of the two, all measured in this run.
Inputs are random patches with unit normals: a step's time does not depend on the pixels.
"""

from __future__ import annotations

import argparse
import time

import torch

from umat_al.losses import LossConfig
from umat_al.model import build_discriminator, build_generator, describe
from umat_al.train import MEMORY_FORMAT, train_step


def batch(b: int, side: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, 3, side, side, generator=g)
    n = torch.randn(b, 3, side, side, generator=g)
    n[:, 2] = n[:, 2].abs() + 0.5
    y = torch.cat([n / n.norm(dim=1, keepdim=True), torch.rand(b, 2, side, side, generator=g)], dim=1)
    return x, y


def step_seconds(preset: str, *, b: int, side: int, steps: int, memory_format: torch.memory_format,
                 ) -> tuple[str, list[float]]:
    torch.manual_seed(0)
    G = build_generator(preset).train().to(memory_format=memory_format)
    D = build_discriminator(preset).train().to(memory_format=memory_format)
    opt_g = torch.optim.AdamW(G.parameters(), lr=2e-4, betas=(0.5, 0.999))
    opt_d = torch.optim.AdamW(D.parameters(), lr=2e-4, betas=(0.5, 0.999))
    losses, rng = LossConfig(), torch.Generator().manual_seed(0)
    x, y = (t.contiguous(memory_format=memory_format) for t in batch(b, side))
    fill = torch.utils.deterministic.fill_uninitialized_memory
    torch.utils.deterministic.fill_uninitialized_memory = False  # as train() runs
    times = []
    try:
        for i in range(steps + 1):
            t0 = time.perf_counter()
            train_step(G, D, opt_g, opt_d, x, y, losses=losses, generator=rng)
            if i:  # the first step is a warm-up
                times.append(time.perf_counter() - t0)
    finally:
        torch.utils.deterministic.fill_uninitialized_memory = fill
    return describe(G), times


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["tiny", "small", "paper"])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--patch", type=int, default=128)
    ap.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"train step (G+D, full losses), batch {args.batch} of {args.patch}² patches, "
          f"{torch.get_num_threads()} torch threads, {args.steps} timed steps after 1 warm-up")
    for preset in args.presets:
        runs: dict[str, list[float]] = {"train layout": [], "contiguous": []}
        for _ in range(2):  # alternate, so load that comes and goes hits both
            for name, fmt in (("train layout", MEMORY_FORMAT), ("contiguous", torch.contiguous_format)):
                size, times = step_seconds(preset, b=args.batch, side=args.patch, steps=args.steps,
                                           memory_format=fmt)
                runs[name] += times
        mean = {k: sum(v) / len(v) for k, v in runs.items()}
        for name, times in runs.items():
            print(f"{preset:>6} {name:>12}: mean {mean[name]:7.3f} s/step, min {min(times):7.3f} s  ({size})",
                  flush=True)
        print(f"{preset:>6}: contiguous / train layout = {mean['contiguous'] / mean['train layout']:.2f}x", flush=True)


if __name__ == "__main__":
    main()
