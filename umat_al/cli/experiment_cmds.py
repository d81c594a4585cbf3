"""`umat-al experiment`: the paper's active-learning experiment, one campaign per strategy and
seed on one catalog, recorded in the repository as it goes, then the comparison report
(pipelines.experiment, pipelines.comparison); `umat-al experiment-table`: the docs' tables,
rendered from those records (pipelines.experiment_table)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Optional

import typer

from pipelines.campaigns import DEFAULT_BUDGETS, DEFAULT_PRESET, DEFAULT_STEPS
from umat_al.cli import app
from umat_al.cli._common import PRESET_HELP, JsonOption, budget_text, console, err_console, listed, user_errors
from umat_al.strategies import PAPER_STRATEGIES, STRATEGIES


def _csv(value: str, what: str) -> list[str]:
    items = [v.strip() for v in value.split(",") if v.strip()]
    if not items:
        raise typer.BadParameter(f"give at least one {what}, comma-separated")
    return items


@app.command()
@user_errors
def experiment(
    library: Annotated[Path, typer.Option("--library", help="Library folder (manifest.csv, scans/, maps/).")],
    strategies: Annotated[str, typer.Option("--strategies", help=f"Comma-separated, of {listed(STRATEGIES)}.")]
    = ",".join(PAPER_STRATEGIES),
    budgets: Annotated[str, typer.Option("--budgets", help="Increasing % of the pool to measure.")]
    = budget_text(DEFAULT_BUDGETS),
    preset: Annotated[str, typer.Option("--preset", help=PRESET_HELP)] = DEFAULT_PRESET,
    steps: Annotated[Optional[int], typer.Option("--steps", help="The most training steps a round may take "
                                                 f"(default: {DEFAULT_STEPS}).")] = None,
    warm_start: Annotated[bool, typer.Option("--warm-start", help="Start each round after a campaign's first "
                                             "from its previous round's model, training warm_epochs passes over "
                                             "the materials added (campaign create --warm-start).")] = False,
    seed: Annotated[Optional[int], typer.Option("--seed", help="Seed of the cold start, training and random picks "
                                                "(default: 0).")] = None,
    seeds: Annotated[Optional[str], typer.Option(
        "--seeds", help="Comma-separated seeds (0,1,2): every strategy runs once with each, and the comparison "
                        "reports the mean over seeds with intervals. Default: the one --seed.")] = None,
    name: Annotated[Optional[str], typer.Option("--name", help="Experiment name (default: the library folder's).")] = None,
    options: Annotated[Optional[list[str]], typer.Option(
        "--set", help="Campaign setting KEY=VALUE (samples, tile, …, train.KEY), as `campaign create`.")] = None,
    db: Annotated[Optional[str], typer.Option(
        "--db", help="Catalog for the experiment, URL or SQLite file (default: ./experiment-NAME.db).")] = None,
    jobs: Annotated[int, typer.Option("--jobs", "-j", help="Worker processes driving the campaigns "
                                      "(one torch thread each); use the number of cores.")] = 1,
    records: Annotated[Optional[str], typer.Option(
        "--records", help="Folder the experiment records every round in, and carries on from (commit it) "
                          "(default: ./experiments/NAME).")] = None,
    turns: Annotated[Optional[int], typer.Option(
        "--turns", help="Stop after this many turns (a round of every campaign each); run the same command "
                        "again to carry on. Default: until every campaign is finished.")] = None,
    as_json: JsonOption = False,
) -> None:
    """Run the paper's active-learning experiment: one campaign per strategy and seed, then a comparison report.

    The strategies share one catalog; each trains only on the materials it asked for.  With the
    option --seeds, every strategy runs with each seed (campaigns NAME-STRATEGY-sSEED; one cold
    start per seed, shared by its strategies), and the comparison gives the mean over seeds with
    intervals, the difference against random, and the share of the pool σ_BRDF needs to match
    random.  With the option --jobs N, the campaigns run in N processes side by side (the same
    rounds as one process).

    Run again with the same arguments, it carries on where it stopped.  Every round is recorded
    as it goes in experiments/NAME (the option --records DIR), to be committed: with no catalog,
    runs folder or library (a fresh clone), the same command rebuilds them from those records
    (the library from its recorded synth settings) without training a finished round again, and
    carries on.  Records of another library, other settings or a code version that changes a
    round's numbers are refused before anything trains.

    Example: umat-al experiment --library lib --strategies sigma_brdf,random --budgets 10,20,40 --preset tiny --steps 200 --seeds 0,1,2
    """
    from pipelines.campaigns import parse_budgets
    from pipelines.experiment import ExperimentConfig, parse_seeds, run_experiment
    from pipelines.recipe import parse_settings
    from umat_al.errors import UmatError

    if seed is not None and seeds is not None:
        raise UmatError(f"--seed {seed} and --seeds {seeds}: give one of them "
                        f"(--seeds {seed} is the same as --seed {seed})")
    config = ExperimentConfig(library=library, strategies=_csv(strategies, "strategy"),
                              budgets=parse_budgets(budgets), preset=preset, steps=steps, warm_start=warm_start,
                              seed=seed or 0,
                              seeds=parse_seeds(seeds) if seeds is not None else None, name=name,
                              db=db, settings=parse_settings(options or []), records=records, turns=turns)

    def say(line: str) -> None:
        err_console.print(line, highlight=False, soft_wrap=True)

    result = run_experiment(config, log=say, jobs=jobs)
    if as_json:
        console.print_json(json.dumps({"html": str(result.html), "json": str(result.json), "catalog": result.url,
                                       "records": str(result.records), "finished": result.finished,
                                       "turns": result.turns, "beats_random": result.beats_random}))
    else:
        console.print(str(result.html), highlight=False, soft_wrap=True)


@app.command("experiment-table")
@user_errors
def experiment_table(
    records: Annotated[Path, typer.Argument(help="An experiment's records folder (experiments/NAME).")],
    metrics: Annotated[str, typer.Option("--metrics", help="Comma-separated test metrics to show.")]
    = "l_brdf,angular_deg",
    by_seed: Annotated[bool, typer.Option("--by-seed", help="Add every evaluated round, seed by seed.")] = False,
) -> None:
    """Print an experiment's tables as markdown, from its records: per budget and strategy the mean over
    seeds, against random the paired difference with its t-interval over seeds and bootstrap interval
    over test materials, and the share of the pool each strategy needs to match random.

    The tables in the docs are pasted from this command, never typed.

    Example: umat-al experiment-table experiments/lab --metrics l_brdf,angular_deg --by-seed
    """
    from pipelines.experiment_records import Records
    from pipelines.experiment_table import render

    typer.echo(render(Records(records), tuple(_csv(metrics, "metric")), seeds=by_seed), nl=False)
