"""Where a whole round's time goes: training, evaluation, scoring and the pick, profiled together.

    .venv/bin/python bench/profile_round.py --library LIB [--budgets 10,20] [--preset tiny]
        [--steps 1500] [--warm-start] [--set KEY=VALUE ...] [--threads 1] [--top 15] [--out DIR]

Imports the library into a new catalog under --out (default: a temporary folder; the test split
as `umat-al experiment` makes it, its measurements revealed), creates a campaign with the
round recipe and the given settings, runs the cold start, measures its picks with the simulated
lab, then runs the first trained round (train → evaluate → score → pick) under cProfile and
torch.profiler at once.  Prints the round's own timings (`Round.timings`: train_s, evaluate_s,
score_s, select_s) with their shares of the round's wall time, the functions that take the most
time of their own (cProfile: Python-level work such as image reading, the catalog, numpy, and each
torch call), and the torch operators by self CPU time (torch.profiler).  With --warm-start the
campaign runs a second trained round (from the first one's model) and profiles that one instead.
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import tempfile
import time
from io import StringIO
from pathlib import Path

import torch
from sqlalchemy import select

from catalog.db import init_catalog
from catalog.models import Campaign, Round
from pipelines import rounds
from pipelines.campaigns import DEFAULT_STEPS, create_campaign, parse_budgets
from pipelines.experiment import import_library
from pipelines.recipe import parse_settings
from pipelines.simulate_lab import simulate_lab

PHASES = ("train_s", "evaluate_s", "score_s", "select_s")


def prepare(out: Path, args) -> tuple:
    """A catalog with the library, the campaign, and every round before the profiled one done and measured."""
    cat = init_catalog(f"sqlite:///{out / 'profile.db'}")
    import_library(cat, args.library, log=print)
    create_campaign(cat, "profile", budgets=parse_budgets(args.budgets), preset=args.preset, steps=args.steps,
                    seed=args.seed, warm_start=args.warm_start, labels="campaign", settings=args.settings)
    before = 2 if args.warm_start else 1  # the cold start; with --warm-start, the first model too
    for _ in range(before):
        rounds.run(cat, "profile", log=print)
        simulate_lab(cat, args.library, campaign="profile")
    return cat


def profiled_round(cat) -> tuple[float, dict, pstats.Stats, torch.profiler.profile]:
    """(wall s, Round.timings, cProfile stats, torch profile) of the next round `round run` takes."""
    py = cProfile.Profile()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        py.enable()
        rounds.run(cat, "profile", log=print)
        py.disable()
        wall = time.perf_counter() - t0
    with cat.session() as s:
        camp = s.scalar(select(Campaign).where(Campaign.name == "profile"))
        rnd = s.scalar(select(Round).where(Round.campaign_id == camp.id, Round.checkpoint_id.is_not(None))
                       .order_by(Round.index.desc()).limit(1))
        timings = dict(rnd.timings or {})
    return wall, timings, pstats.Stats(py), prof


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--library", type=Path, required=True, help="a library folder (manifest.csv)")
    ap.add_argument("--budgets", default="10,20", help="the campaign's budgets; the first is the cold start's")
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--steps", type=int, default=DEFAULT_STEPS, help="the most steps a round may train")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--warm-start", action="store_true", help="profile a warm-started second trained round")
    ap.add_argument("--set", dest="options", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--top", type=int, default=15)
    ap.add_argument("--out", type=Path, help="the folder for the catalog (default: a temporary one)")
    args = ap.parse_args()
    args.settings = parse_settings(args.options)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or Path(tmp)
        out.mkdir(parents=True, exist_ok=True)
        cat = prepare(out, args)
        wall, timings, stats, prof = profiled_round(cat)
        cat.close()
    print(f"\nthe round: {wall:.1f} s wall, {args.threads} thread(s)")
    for key in PHASES:
        if key in timings:
            print(f"  {key[:-2]:<9} {timings[key]:8.1f} s  {timings[key] / wall:6.1%}")
    rest = wall - sum(timings.get(k, 0.0) for k in PHASES)
    print(f"  {'other':<9} {rest:8.1f} s  {rest / wall:6.1%}  (the round's bookkeeping, its report)")
    text = StringIO()
    stats.stream = text
    stats.sort_stats("tottime").print_stats(args.top)
    print(f"\nfunctions by their own time (cProfile, top {args.top}):")
    print("\n".join(line for line in text.getvalue().splitlines() if line.strip()))
    print(f"\ntorch operators by self CPU time (torch.profiler, top {args.top}):")
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=args.top))


if __name__ == "__main__":
    main()
