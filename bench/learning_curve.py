"""The learning curve of the round recipe: what one more measured swatch buys.

    .venv/bin/python bench/learning_curve.py --library LIB [--fractions 10,20,40,60,80,100]
        [--seeds 0,1,2] [--preset tiny] [--steps 1500] [--out learning-curve] [--threads 1]
        [--warm] [--set train.l1_warmup=1.0 ...]

The library's test split is the catalog's (`catalog.splits`: ~10% per family, the same seeded
hash), the rest is the pool.  For every share of the pool and seed, a family-stratified random
subset (the cold-start pick, `umat_al.strategies.stratified_random`) is trained exactly as a
campaign's round trains it (`pipelines.recipe.round_training`: the validation carve-out, the
epoch budget within [min_steps, --steps], the recipe of `pipelines.recipe.ROUND_TRAIN`) and
evaluated on the test split beside the trivial predictor; `--set` changes campaign settings as
`umat-al campaign create --set` does (e.g. `train.l1_warmup=0.8` to add the sharpening phase),
and the results of other settings go to their own folder.  `--warm` trains each share after the
first from the previous share's model of the seed (the subsets nest: the stratified pick is greedy)
with a warm-started round's budget (`warm_epochs` passes over the materials added), as a campaign
made with `--warm-start` trains its rounds.  Each run's metrics are written to
OUT/LIBNAME[-SETTINGS]/F-seedS.json as soon as it ends and its model stays beside it in F-seedS/,
so a killed bench carries on where it stopped when run again.  A row records the settings `umat-al
synth` made the library with, the round recipe it trained with and the commit it ran at; a row of
another library or another recipe in the same folder is refused.  The rows are small: `--out bench/results/learning-curve` keeps them in the repository
(the models beside them are ignored by git), so a curve carries on across machines too.  Prints, per share, mean ± sd over the
seeds of the test L_BRDF, angular error, Pearson(σ_BRDF, L_BRDF) and the coverage of the 80%
interval of σ_BRDF's calibration (fitted on the run's validation carve-out, checked on the test
split), and the ratio of the 100% values to the 10% ones.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import subprocess
import time
from collections import defaultdict
from pathlib import Path

import torch

from catalog.models import Campaign
from catalog.names import safe_child
from catalog.splits import split_key
from pipelines.evaluation import calibrate, pool_means, test_metrics
from pipelines.formatting import fmt
from pipelines.recipe import AT_CREATION, ROUND_TRAIN, maps_tiles, parse_settings, round_training, setting
from umat_al import checkpoint
from umat_al.data import read_library
from umat_al.strategies import Candidate, stratified_random
from umat_al.train import train

REPORTED = ("l_brdf", "angular_deg", "rough_l1", "spec_l1", "trivial_l_brdf", "trivial_angular_deg",
            "skill_l_brdf", "skill_angular_deg", "pearson_sigma_lbrdf", "spearman_sigma_lbrdf")


def split(pairs, *, fraction: float = 0.1, seed: int = 0):
    """(pool, test) as the catalog assigns them to a library imported in one go."""
    by_family = defaultdict(list)
    for p in pairs:
        by_family[p.family].append(p)
    test = set()
    for members in by_family.values():
        ranked = sorted(members, key=lambda p: split_key(seed, p.code))
        test.update(p.code for p in ranked[:round(fraction * len(members))])
    return [p for p in pairs if p.code not in test], [p for p in pairs if p.code in test]


def subset(pool, share: float, seed: int):
    """The family-stratified random `share` (%) of the pool a campaign's cold start would pick."""
    k = min(len(pool), math.ceil(share * len(pool) / 100 - 1e-9))
    picks = stratified_random([Candidate(p.code, p.family) for p in pool], k, seed=seed)
    chosen = {c.code for c in picks}
    return [p for p in pool if p.code in chosen]


def anchor_subset(pool, share: float, seed: int):
    """The `share` (%) of the pool that `shared/anchors/plain_unet.py --n-train N --seed S` trains
    on (N = the same count as `subset`): its families' members shuffled by random.Random(seed) in
    the pool's order, then taken one per family in family order, round after round.  With it a
    round recipe and the anchor are compared on the very same materials, seed by seed."""
    import random

    k = min(len(pool), math.ceil(share * len(pool) / 100 - 1e-9))
    rng, by_family = random.Random(seed), defaultdict(list)
    for p in pool:
        by_family[p.family].append(p)
    for members in by_family.values():
        rng.shuffle(members)
    chosen, i = [], 0
    while len(chosen) < k:
        chosen += [by_family[f][i] for f in sorted(by_family) if i < len(by_family[f])][:k - len(chosen)]
        i += 1
    return chosen


def measure(camp: Campaign, model, test, measured, val, seed: int) -> tuple[dict, dict]:
    """(test summary, calibration row) of a trained model: test_metrics on the test split beside
    the trivial predictor of the measured set, and σ_BRDF's calibration fitted on the validation
    carve-out (pipelines.evaluation.calibrate), checked on the same test rows."""
    how = dict(samples=setting(camp, "samples"), tile=setting(camp, "tile"), overlap=setting(camp, "overlap"),
               seed=seed, pixels=setting(camp, "score_pixels"), maps_tiles=maps_tiles(camp))
    evaluated = test_metrics(model, [(p.code, p.family, p.scan, p.maps) for p in test], [],
                             trivial=pool_means([p.maps for p in measured]), **how)
    cal = calibrate(model, [(p.code, p.family, p.scan, p.maps) for p in val], evaluated["per_material"], **how)
    checked = cal["test"] or {}
    return evaluated["test"], {"calibration_slope": (cal["fit"] or {}).get("b"), "coverage": checked.get("coverage"),
                               "calibration_error": checked.get("calibration_error"),
                               "calibration_why_not": cal["why_not"]}


def run_one(pool, test, share: float, seed: int, args, out: Path, warm: float | None = None) -> dict:
    """Train and evaluate one (share, seed); reuse its result file when it exists (adding the
    calibration's coverage to one written before the bench measured it).  `warm`: the share whose
    model (of the same seed, in `out`) this one starts from, as a warm-started round does."""
    result, run = out / f"{share:g}-seed{seed}.json", out / f"{share:g}-seed{seed}"
    camp = Campaign(name="learning-curve", preset=args.preset, steps=args.steps, seed=seed,
                    settings={"samples": args.samples, **AT_CREATION, **args.settings})
    measured = (anchor_subset if args.subset == "anchor" else subset)(pool, share, seed)
    if result.is_file():
        row = json.loads(result.read_text())
        if row.get("library", args.made) != args.made:
            raise SystemExit(f"{result}: measured on another library ({row['library']}) than {args.library} "
                             f"({args.made}); give another --out")
        recorded = {key: row.get(key) for key in ("preset", "max_steps", "settings", "subset", "recipe", "warm_from")
                    if key in row or key == "warm_from"}
        asked = {"preset": args.preset, "max_steps": args.steps, "settings": args.settings, "subset": args.subset,
                 "recipe": recipe(args.settings), "warm_from": warm}
        if any(json.dumps(value, sort_keys=True) != json.dumps(asked[key], sort_keys=True)
               for key, value in recorded.items()):
            raise SystemExit(f"{result}: trained with {json.dumps(recorded, sort_keys=True)}, not "
                             f"{json.dumps({k: asked[k] for k in recorded}, sort_keys=True)}; give another --name")
        if "coverage" not in row and run.is_dir():
            codes = set(row.get("validation") or _held_out(run))
            _, calibration = measure(camp, checkpoint.load_generator(run), test, measured,
                                     [p for p in measured if p.code in codes], seed)
            row.update(calibration)
            checkpoint.write_json_atomic(result, row)
        return row
    start = out / f"{warm:g}-seed{seed}" if warm is not None else None
    if start is not None and not start.is_dir():
        raise SystemExit(f"{start}: the {warm:g}% model a warm-started {share:g}% row starts from is not there "
                         f"(its row was trained elsewhere); run the shares from {warm:g}% in this folder")
    fit, val, config = round_training(camp, measured, warm_from=None if start is None else
                                      set(json.loads((start / checkpoint.HELDOUT).read_text())["train"]))
    t0 = time.perf_counter()
    trained = train(fit, run, config, val_pairs=val, resume=True, progress=False, init_weights=start)
    train_s = time.perf_counter() - t0
    metrics, calibration = measure(camp, checkpoint.load_generator(trained.run_dir), test, measured, val, seed)
    row = {"share": share, "seed": seed, "n_measured": len(measured), "n_fit": len(fit), "n_val": len(val),
           "validation": [p.code for p in val],
           "steps": config.steps, "steps_done": trained.step, "best_step": (trained.best or {}).get("step"),
           "train_s": round(train_s, 1), "threads": torch.get_num_threads(), "library": args.made, "code": args.code,
           "preset": args.preset, "max_steps": args.steps, "settings": args.settings, "subset": args.subset,
           "recipe": recipe(args.settings), "warm_from": warm, **{k: metrics.get(k) for k in REPORTED},
           **calibration}
    checkpoint.write_json_atomic(result, row)
    return row


def recipe(settings: dict) -> dict:
    """The round recipe a row trains with: ROUND_TRAIN under the `train` setting (JSON types), so
    that a row of another default recipe is refused, not mixed in."""
    return json.loads(json.dumps({**ROUND_TRAIN, **settings.get("train", {})}))


def made_with(library: Path) -> dict | None:
    """The settings `umat-al synth` made the library with (its synth.json), None for another library."""
    try:
        return json.loads((library / "synth.json").read_text())["settings"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def code_version() -> str | None:
    """The commit this bench runs at (+ "-dirty" with uncommitted changes), None outside a git clone."""
    try:
        git = ["git", "-C", str(Path(__file__).resolve().parent)]
        head = subprocess.run([*git, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True)
        dirty = subprocess.run([*git, "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return None
    return head.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")



def _held_out(run: Path) -> list[str]:
    """The validation codes a run recorded (umat_al.checkpoint.HELDOUT)."""
    return json.loads((run / checkpoint.HELDOUT).read_text())["held_out"]


def summary(rows: list[dict]) -> list[str]:
    """Mean ± sd over seeds per share (the mean alone from one seed), and the ratios of the largest
    share's means to the smallest's (100% / 10% for the whole curve)."""
    by_share = defaultdict(list)
    for r in rows:
        by_share[r["share"]].append(r)
    lines, means = [], {}
    for share in sorted(by_share):
        group = by_share[share]
        cells = []
        for key in ("l_brdf", "angular_deg", "skill_l_brdf", "skill_angular_deg", "pearson_sigma_lbrdf", "coverage"):
            vals = [r[key] for r in group if r.get(key) is not None]
            if not vals:
                cells.append(f"{key} —")
                continue
            means[share, key] = statistics.mean(vals)
            sd = f" ± {statistics.stdev(vals):.4f}" if len(vals) > 1 else ""  # no spread from one seed
            cells.append(f"{key} {means[share, key]:.4f}{sd}")
        cost = sum(r["train_s"] for r in group)
        lines.append(f"{share:>5g}%  n={group[0]['n_measured']:<4} seeds={len(group)}  " + "  ".join(cells)
                     + f"  train {cost:.0f} s")
    low, high = min(by_share, default=None), max(by_share, default=None)
    for key in ("angular_deg", "l_brdf"):
        if low != high and (low, key) in means and (high, key) in means:
            lines.append(f"{key}: {high:g}% / {low:g}% = {means[high, key] / means[low, key]:.3f}")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, required=True, help="a synth library (manifest.csv)")
    ap.add_argument("--fractions", default="10,20,40,60,80,100")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--steps", type=int, default=1500, help="the most steps a round may train")
    ap.add_argument("--samples", type=int, default=12)
    ap.add_argument("--out", type=Path, default=Path("learning-curve"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--subset", choices=("stratified", "anchor"), default="stratified",
                    help="the cold start's stratified pick (default) or the plain U-Net anchor's own subset")
    ap.add_argument("--name", help="the results' folder is LIBNAME-NAME (default: LIBNAME and the settings)")
    ap.add_argument("--warm", action="store_true",
                    help="each share after the first starts from the previous share's model of its seed, with "
                         "the warm-started round's budget (warm_epochs over the materials added; subsets nest)")
    ap.add_argument("--set", dest="options", action="append", default=[], metavar="KEY=VALUE",
                    help="a campaign setting (val_fraction=0.2, train.l1_warmup=0.8, …)")
    args = ap.parse_args()
    args.settings = parse_settings(args.options)
    args.made, args.code = made_with(args.library), code_version()
    torch.set_num_threads(args.threads)
    shares = [float(v) for v in args.fractions.split(",")]
    seeds = [int(v) for v in args.seeds.split(",")]
    if len(set(seeds)) != len(seeds):
        raise SystemExit(f"--seeds {args.seeds}: a seed repeats")
    pool, test = split(read_library(args.library))
    if args.name:
        out = args.out / f"{args.library.resolve().name}-{safe_child(args.out, args.name).name}"
    else:
        preset = [] if args.preset == "tiny" else [f"preset={args.preset}"]  # tiny: the folders of before
        out = args.out / "-".join([args.library.resolve().name, *preset, *sorted(args.options)])
    out.mkdir(parents=True, exist_ok=True)
    print(f"{args.library}: pool {len(pool)}, test {len(test)}; preset {args.preset}, at most {args.steps} steps, "
          f"{args.threads} thread(s)", flush=True)
    rows = []
    if args.warm and args.subset != "stratified":
        raise SystemExit("--warm: the anchor's subsets do not nest; use the stratified subsets")
    if args.warm and shares != sorted(set(shares)):
        raise SystemExit(f"--fractions {args.fractions}: a warm-started curve needs increasing shares")
    for seed in seeds:
        for i, share in enumerate(shares):
            row = run_one(pool, test, share, seed, args, out, warm=shares[i - 1] if args.warm and i else None)
            rows.append(row)
            print(f"  {share:g}% seed {seed}: L_BRDF {fmt(row['l_brdf'])} (trivial {fmt(row['trivial_l_brdf'])}), "
                  f"angular {fmt(row['angular_deg'])}° (trivial {fmt(row['trivial_angular_deg'])}°), "
                  f"Pearson {fmt(row['pearson_sigma_lbrdf'])}, coverage {fmt(row.get('coverage'))}, "
                  f"{row['steps_done']} steps, {row['train_s']:.0f} s", flush=True)
    print("\n".join(summary(rows)))


if __name__ == "__main__":
    main()
