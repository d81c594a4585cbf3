"""Warm-started rounds against rounds trained from scratch, from the learning curve's rows.

    .venv/bin/python bench/warm_vs_scratch.py --warm bench/results/learning-curve/library-warm150 \
        --scratch bench/results/learning-curve/library-default-normals5 [--shares 20,40]

Both folders hold `bench/learning_curve.py` rows (SHARE-seedS.json) of the same library and seeds:
`--warm` a curve run with `--warm` (each share from the previous share's model), `--scratch` one
trained from scratch (several folders may be given; the first that has a row is read).  Prints, as
markdown, per share and seed the test angular error, L_BRDF and Pearson(σ_BRDF, L_BRDF) of both, the
steps and training seconds of each, and per share the mean paired difference (warm − scratch) with
its 95% t-interval over the seeds; the warm curve's cost also counts the models it starts from.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pipelines.seed_stats import over_seeds, t_interval

METRICS = (("angular_deg", "angular °", 2), ("l_brdf", "L_BRDF", 4), ("pearson_sigma_lbrdf", "Pearson", 2))


def rows(folder: Path) -> dict[tuple[float, int], dict]:
    """{(share, seed): row} of a learning-curve folder."""
    out = {}
    for path in sorted(folder.glob("*-seed*.json")):
        row = json.loads(path.read_text())
        out[float(row["share"]), int(row["seed"])] = row
    return out


def chain_cost(warm: dict, share: float, seed: int) -> tuple[int, float]:
    """(steps, training s) of the warm model at `share` with every model it was started from."""
    steps, seconds, at = 0, 0.0, share
    while at is not None:
        row = warm[at, seed]
        steps, seconds, at = steps + row["steps_done"], seconds + row["train_s"], row.get("warm_from")
    return steps, seconds


def table(warm: dict, scratch: list[dict], shares: list[float]) -> list[str]:
    head = ["share", "seed", *(f"{label} warm / scratch" for _, label, _ in METRICS),
            "steps warm (chain) / scratch", "train s warm (chain) / scratch"]
    lines = ["| " + " | ".join(head) + " |", "| " + " | ".join("---:" for _ in head) + " |"]
    diffs: dict[tuple[float, str], list[float]] = {}
    for share in shares:
        for (s, seed), w in sorted(warm.items()):
            if s != share:
                continue
            base = next((f[share, seed] for f in scratch if (share, seed) in f), None)
            if base is None:
                continue
            if base.get("library") != w.get("library"):
                raise SystemExit(f"{share:g}% seed {seed}: the scratch row is of another library "
                                 f"({base.get('library')}) than the warm one ({w.get('library')})")
            cells = []
            for key, _, digits in METRICS:
                cells.append(f"{w[key]:.{digits}f} / {base[key]:.{digits}f}")
                diffs.setdefault((share, key), []).append(w[key] - base[key])
            steps, seconds = chain_cost(warm, share, seed)
            cells += [f"{w['steps_done']} ({steps}) / {base['steps_done']}",
                      f"{w['train_s']:.0f} ({seconds:.0f}) / {base['train_s']:.0f}"]
            lines.append(f"| {share:g}% | {seed} | " + " | ".join(cells) + " |")
    lines += ["", "| share | seeds | " + " | ".join(f"{label}: warm − scratch (95% t-interval)"
                                                    for _, label, _ in METRICS) + " |",
              "| ---: | ---: | " + " | ".join("---" for _ in METRICS) + " |"]
    for share in shares:
        cells, n = [], 0
        for key, _, digits in METRICS:
            values = diffs.get((share, key), [])
            n = len(values)
            if not values:
                cells.append("—")
                continue
            stats = over_seeds(dict(enumerate(values)))
            interval = t_interval(stats)
            span = f" [{interval[0]:+.{digits}f}, {interval[1]:+.{digits}f}]" if interval else ""
            cells.append(f"{stats['mean']:+.{digits}f}{span}")
        lines.append(f"| {share:g}% | {n} | " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--warm", type=Path, required=True)
    ap.add_argument("--scratch", type=Path, action="append", required=True)
    ap.add_argument("--shares", default="20,40")
    args = ap.parse_args()
    print("\n".join(table(rows(args.warm), [rows(f) for f in args.scratch],
                          [float(v) for v in args.shares.split(",")])))


if __name__ == "__main__":
    main()
