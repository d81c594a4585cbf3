"""Training-step time per preset: one G+D step (full L_G and L_D) on a batch of 8 random 128² patches.

    .venv/bin/python bench/bench_train_step.py [--presets tiny small paper] [--steps 3] [--threads N]

Prints, per preset, the generator's size and the mean / min seconds of a step after one warm-up
step, all measured in this run.  Inputs are random patches with unit normals: the time of a
step does not depend on what the pixels show.
"""

from __future__ import annotations

import argparse
import time

import torch

from umat_al.losses import LossConfig, discriminator_loss, generator_loss
from umat_al.model import build_discriminator, build_generator, describe


def batch(b: int, side: int, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(b, 3, side, side, generator=g)
    n = torch.randn(b, 3, side, side, generator=g)
    n[:, 2] = n[:, 2].abs() + 0.5
    y = torch.cat([n / n.norm(dim=1, keepdim=True), torch.rand(b, 2, side, side, generator=g)], dim=1)
    return x, y


def step_seconds(preset: str, *, b: int, side: int, steps: int) -> tuple[str, list[float]]:
    torch.manual_seed(0)
    G, D = build_generator(preset).train(), build_discriminator(preset).train()
    opt_g = torch.optim.AdamW(G.parameters(), lr=2e-4, betas=(0.5, 0.999))
    opt_d = torch.optim.AdamW(D.parameters(), lr=2e-4, betas=(0.5, 0.999))
    losses, rng = LossConfig(), torch.Generator().manual_seed(0)
    x, y = batch(b, side)
    times = []
    for i in range(steps + 1):
        t0 = time.perf_counter()
        fake = G(x)
        d_total, _ = discriminator_loss(D, x, y, fake, config=losses, generator=rng)
        opt_d.zero_grad(set_to_none=True)
        d_total.backward()
        opt_d.step()
        D.requires_grad_(False)
        g_total, _ = generator_loss(fake, y, scan=x, discriminator=D, config=losses, generator=rng)
        opt_g.zero_grad(set_to_none=True)
        g_total.backward()
        opt_g.step()
        D.requires_grad_(True)
        if i:  # the first step is a warm-up
            times.append(time.perf_counter() - t0)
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
        size, times = step_seconds(preset, b=args.batch, side=args.patch, steps=args.steps)
        print(f"{preset:>6}: mean {sum(times) / len(times):7.3f} s/step, min {min(times):7.3f} s  ({size})",
              flush=True)


if __name__ == "__main__":
    main()
