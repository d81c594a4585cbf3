"""The issue's plain residual U-Net, rebuilt outside the product, on a share of the pool.

    .venv/bin/python bench/plain_unet.py --library LIB [--share 20] [--seed 0] [--steps 870]
        [--norm batch|group|none] [--threads 1] [--minutes M] [--fitted]

Issue 8 measured "a plain residual U-Net (2.7 M parameters, L1 on the 5 maps only, AdamW lr 2e-3
with cosine decay, batch 16 of 64² crops)" at 0.244 / 15.8° on 51 materials after 3 minutes;
its layers were not given.  This one: residual blocks (3×3 conv, norm, ReLU, twice; 1×1 skip),
widths 32-64-128-256, max-pool down, transposed-conv up, 5 outputs (unit normals with z > 0,
sigmoid roughness and specular), trained on the same family-stratified subset as
bench/learning_curve.py (no validation carve-out), evaluated on the test split with whole-scan
tiles.  Prints the test L_BRDF, angular error, roughness and specular L1; with `--fitted`, the same on
the materials it was fitted on (what the model fits, not what it generalises to: bench/train_gap.py).
`--minutes M` trains for M wall-minutes instead of a step count (the issue's "after 3 wall-minutes"),
the cosine schedule then over the steps the first 20 took on average.
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from learning_curve import split, subset
from umat_al import mapio
from umat_al.data import PairDataset, read_library
from umat_al.infer import predict_tiled
from umat_al.io import read_scan
from umat_al.metrics import table2


def norm_layer(kind: str, channels: int) -> nn.Module:
    return {"batch": lambda: nn.BatchNorm2d(channels), "group": lambda: nn.GroupNorm(8, channels),
            "none": nn.Identity}[kind]()


class Res(nn.Module):
    def __init__(self, a: int, b: int, norm: str):
        super().__init__()
        self.body = nn.Sequential(nn.Conv2d(a, b, 3, padding=1), norm_layer(norm, b), nn.ReLU(),
                                  nn.Conv2d(b, b, 3, padding=1), norm_layer(norm, b))
        self.skip = nn.Conv2d(a, b, 1) if a != b else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.skip(x))


class PlainUNet(nn.Module):
    def __init__(self, widths=(32, 64, 128, 256), norm: str = "batch"):
        super().__init__()
        self.stem = Res(3, widths[0], norm)
        self.down = nn.ModuleList(nn.Sequential(nn.MaxPool2d(2), Res(a, b, norm)) for a, b in zip(widths, widths[1:]))
        self.up = nn.ModuleList(nn.ConvTranspose2d(b, a, 2, stride=2) for a, b in zip(widths, widths[1:]))
        self.dec = nn.ModuleList(Res(2 * a, a, norm) for a in widths[:-1])
        self.out = nn.Conv2d(widths[0], 5, 1)
        self.multiple = 2 ** (len(widths) - 1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        height, width = x.shape[-2:]
        x = F.pad(x, (0, -width % self.multiple, 0, -height % self.multiple), mode="reflect")
        h = self.stem(x)
        skips = [h]
        for down in self.down:
            h = down(h)
            skips.append(h)
        skips.pop()
        for i in reversed(range(len(self.up))):
            h = self.dec[i](torch.cat([self.up[i](h), skips.pop()], 1))
        o = self.out(h)[..., :height, :width]
        n = torch.cat([o[:, :2], F.softplus(o[:, 2:3])], 1)
        return torch.cat([n / n.norm(dim=1, keepdim=True).clamp_min(1e-6), torch.sigmoid(o[:, 3:])], 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, required=True)
    ap.add_argument("--share", type=float, default=20.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--steps", type=int, default=870)
    ap.add_argument("--norm", choices=("batch", "group", "none"), default="batch")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--minutes", type=float, default=None, help="train this long instead of --steps")
    ap.add_argument("--fitted", action="store_true", help="also measure on the materials it was fitted on")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    pool, test = split(read_library(args.library))
    fit = subset(pool, args.share, args.seed)
    data = PairDataset(fit)
    torch.manual_seed(args.seed)
    model = PlainUNet(norm=args.norm).to(memory_format=torch.channels_last)
    print(f"plain U-Net ({args.norm} norm), {sum(p.numel() for p in model.parameters()):,} parameters, "
          f"{len(fit)} materials, " + (f"{args.minutes:g} minutes" if args.minutes is not None else f"{args.steps} steps"),
          flush=True)
    opt = torch.optim.AdamW(model.parameters(), 2e-3)
    warm, steps = 20, args.steps
    gen = torch.Generator().manual_seed(args.seed)
    t0 = time.perf_counter()
    i = 0
    while i < steps:
        lr = 2e-3 * min(1.0, (i + 1) / warm) * 0.5 * (1 + math.cos(math.pi * i / steps))
        for group in opt.param_groups:
            group["lr"] = lr
        x, y = data.sample(16, 64, generator=gen)
        err = (model(x.contiguous(memory_format=torch.channels_last)) - y).abs().mean(dim=(0, 2, 3))
        loss = err[:3].sum() / 3 + err[3] + err[4]
        opt.zero_grad()
        loss.backward()
        opt.step()
        i += 1
        if args.minutes is not None and i == warm:  # the budget in steps, at the pace of the first ones
            steps = max(warm + 1, round(args.minutes * 60 / ((time.perf_counter() - t0) / warm)))
            print(f"  {args.minutes:g} minutes at {(time.perf_counter() - t0) / warm:.3f} s/step: {steps} steps",
                  flush=True)
    train_s = time.perf_counter() - t0
    model.eval()
    groups = {"test": test, **({"fitted": fit} if args.fitted else {})}
    print(f"trained {train_s:.0f} s, {i} steps", flush=True)
    for name, members in groups.items():
        with torch.no_grad():
            rows = [table2(torch.from_numpy(mapio.read_maps(p.maps).to_array()), torch.from_numpy(np.ascontiguousarray(
                predict_tiled(model, read_scan(p.scan).rgb, tile=256, overlap=32).maps, dtype=np.float32)))
                for p in members]
        print(f"{name} ({len(members)} materials): " + ", ".join(
            f"{k} {np.mean([r[k] for r in rows]):.4f}" for k in ("l_brdf", "angular_deg", "rough_l1", "spec_l1")),
            flush=True)


if __name__ == "__main__":
    main()
