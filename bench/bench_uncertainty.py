"""What MC-Dropout uncertainty costs next to one deterministic forward, and how well the pixel-subset
estimator ranks a pool.

    .venv/bin/python bench/bench_uncertainty.py [--sizes 256 512] [--samples 20] [--pixels 2048 4096]
                                               [--repeats 3] [--pool 20] [--pool-size 256] [--threads 2]

Per size: one deterministic forward of the "small" generator (~5.3 M parameters); ours = trunk once
+ heads N times + σ maps + σ_BRDF over the 50 pairs, at every pixel and on each `--pixels` subset;
naive = N full forwards + the same σ.  Median wall and CPU time of `--repeats` after one warm-up,
torch threads = the machine's cores unless `--threads`.  Then, over `--pool` synthetic materials (all 14 families, several seeds), the
Spearman rank agreement of the subset σ_BRDF with the all-pixel one: on the same samples (the
pixel sampling alone; samples = the measured maps perturbed by material- and region-dependent
noise, so the pool has real differences to rank), and for the untrained generator from
mc_predict(pixels=) (its own dropout draws) next to two all-pixel runs with different seeds (the
Monte-Carlo noise that bounds any estimator; untrained, its σ barely differ between scans).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from umat_al.model import build_generator, parameter_count
from umat_al.synth import FAMILIES, generate_material
from umat_al.uncertainty import mc_predict, mc_predict_naive, sigma_brdf


def median_time(fn, repeats: int) -> tuple[float, float]:
    """Median (wall, CPU) seconds of `repeats` calls after one warm-up.  CPU time (all threads) is
    the steadier number on a shared machine; with --threads 1 it is the work itself."""
    fn()
    walls, cpus = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus)


def spearman(a: list[float], b: list[float]) -> float:
    def ranks(v: list[float]) -> torch.Tensor:
        return torch.tensor(v, dtype=torch.float64).argsort().argsort().double()

    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    return float((ra * rb).sum() / (ra.norm() * rb.norm()))


def timing(model, size: int, args) -> None:
    x = torch.rand(3, size, size, generator=torch.Generator().manual_seed(size))
    n = args.samples
    with torch.no_grad():
        forward = median_time(lambda: model(x[None]), args.repeats)
    rows = [("ours, every pixel", median_time(lambda: mc_predict(model, x, samples=n, seed=0), args.repeats),
             mc_predict(model, x, samples=n, seed=0).timings)]
    for pixels in args.pixels:
        run = lambda: mc_predict(model, x, samples=n, seed=0, pixels=pixels)
        rows.append((f"ours, {pixels}-pixel subset", median_time(run, args.repeats), run().timings))
    rows.append(("naive, N forwards + sigma",
                 median_time(lambda: mc_predict_naive(model, x, samples=n, seed=0), max(1, args.repeats // 2)), None))
    print(f"\n{size}x{size}, N={n}, |S|=50        wall s   x fwd    CPU s   x fwd   (parts, wall s)")
    print(f"  {'forward (deterministic)':29s} {forward[0]:8.3f} {1:7.2f} {forward[1]:8.3f} {1:7.2f}")
    for label, (wall, cpu), parts in rows:
        detail = ", ".join(f"{k} {v:.3f}" for k, v in parts.items() if k != "total") if parts else ""
        print(f"  {label:29s} {wall:8.3f} {wall / forward[0]:7.2f} {cpu:8.3f} {cpu / forward[1]:7.2f}   {detail}")


def perturbed(maps: torch.Tensor, samples: int, seed: int) -> torch.Tensor:
    """N samples (N,5,H,W) around a map stack: per-material scale in [0.02, 0.08], spatially smooth
    modulation in [0.25, 1.75] (some regions far less certain than others)."""
    g = torch.Generator().manual_seed(seed)
    size = maps.shape[-2:]
    scale = 0.02 + 0.06 * float(torch.rand((), generator=g))
    field = torch.nn.functional.avg_pool2d(torch.rand(1, 1, *size, generator=g), 31, stride=1, padding=15,
                                           count_include_pad=False)[0]
    field = (field - field.min()) / (field.max() - field.min()).clamp_min(1e-9)
    amp = scale * (0.25 + 1.5 * field)
    noise = torch.randn(samples, 5, *size, generator=g) * amp
    normals = torch.nn.functional.normalize(maps[None, :3] + noise[:, :3] * torch.tensor([1.0, 1.0, 0.0])[:, None, None],
                                            dim=1)
    rest = (maps[None, 3:] + 0.5 * noise[:, 3:]).clamp(0, 1)
    return torch.cat([normals, rest], dim=1)


def rank_agreement(model, args) -> None:
    families = list(FAMILIES)
    materials = [generate_material(families[i % len(families)], size=args.pool_size, seed=i // len(families))
                 for i in range(args.pool)]
    print(f"\nrank agreement over {args.pool} synthetic materials at {args.pool_size}^2 "
          f"({args.pool_size ** 2} pixels):")
    draws = [perturbed(m.maps.to_tensor(), args.samples, seed=i) for i, m in enumerate(materials)]
    full = [sigma_brdf(u)[0] for u in draws]
    for pixels in args.pixels:
        report(f"perturbed measured maps, same samples, {pixels} px", [sigma_brdf(u, pixels=pixels)[0] for u in draws],
               full)
    scans = [torch.from_numpy(m.scan) for m in materials]
    full = [mc_predict(model, x, samples=args.samples, seed=0).sigma_brdf for x in scans]
    for pixels in args.pixels:
        report(f"untrained generator, mc_predict(pixels={pixels})",
               [mc_predict(model, x, samples=args.samples, seed=0, pixels=pixels).sigma_brdf for x in scans], full)
    report("untrained generator, all pixels, seed 1 vs seed 0 (MC noise)",
           [mc_predict(model, x, samples=args.samples, seed=1).sigma_brdf for x in scans], full)


def report(label: str, estimate: list[float], full: list[float]) -> None:
    spread = max(full) - min(full)
    worst = max(abs(a - b) for a, b in zip(estimate, full))
    print(f"  {label:64s} Spearman {spearman(estimate, full):6.3f}; sigma_BRDF {min(full):.3f} .. {max(full):.3f}, "
          f"max |difference| {worst:.4f} ({100 * worst / max(spread, 1e-12):.1f}% of the range)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[256, 512])
    parser.add_argument("--samples", type=int, default=20)
    parser.add_argument("--pixels", type=int, nargs="+", default=[2048, 4096])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--pool", type=int, default=20)
    parser.add_argument("--pool-size", type=int, default=256)
    parser.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = build_generator("small").eval()
    print(f"bench_uncertainty: generator 'small', {parameter_count(model) / 1e6:.2f} M parameters, "
          f"{torch.get_num_threads()} threads, load average {os.getloadavg()[0]:.1f}")
    for size in args.sizes:
        timing(model, size, args)
    rank_agreement(model, args)
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
