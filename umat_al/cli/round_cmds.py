"""Active-learning commands: campaign create/list, round run/status, next, skip, simulate-lab."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich import box
from rich.table import Column, Table

from pipelines.campaigns import DEFAULT_BUDGETS, DEFAULT_PRESET, DEFAULT_STEPS, DEFAULT_STRATEGY
from pipelines.recipe import DEFAULTS
from umat_al.cli import app
from umat_al.cli._common import (EXIT_WRITE, PRESET_HELP, DbOption, JsonOption, StoreOption, budget_text, console,
                                 listed, user_errors, writes_into)
from umat_al.cli._console import TextConsole, labelled
from umat_al.cli._logging import PipelineLog, situate, training_progress
from umat_al.cli.split_cmds import print_split, split_summary
from umat_al.strategies import STRATEGIES

campaigns = typer.Typer(help="Create and list active-learning campaigns.", no_args_is_help=True)
rounds = typer.Typer(help="Run and inspect active-learning rounds.", no_args_is_help=True)
app.add_typer(campaigns, name="campaign")
app.add_typer(rounds, name="round")

CampaignOption = Annotated[Optional[str], typer.Option(
    "--campaign", "-c", help="Campaign name (default: the only one).")]


def _say(text: str) -> None:
    console.print(text, soft_wrap=True)


def _num(value, digits: int = 4) -> str:
    return f"{value:.{digits}g}" if isinstance(value, (int, float)) and value == value else "—"


def _print_whole(table: Table) -> None:
    """Print at the table's natural width, even past a narrow terminal's: every value whole
    ("sigma_b…" tells a curator nothing); the terminal wraps the long lines."""
    need = console.measure(table, options=console.options.update_width(10_000)).maximum
    (console if need <= console.width else TextConsole(width=need)).print(table)


def _name(header: str, values: list[str]) -> Column:
    """A column of names (campaign, strategy, code) that a narrow terminal must not cut short
    ("sigma_b…"): the other columns wrap first."""
    return Column(header, no_wrap=True, min_width=max(map(len, values), default=1))


@campaigns.command("create")
@user_errors
def campaign_create(
    name: Annotated[str, typer.Argument(help="Campaign name (also its folder under the runs directory).")],
    strategy: Annotated[str, typer.Option("--strategy", "-s", help=f"{listed(STRATEGIES)}.")] = DEFAULT_STRATEGY,
    budgets: Annotated[str, typer.Option("--budgets", help="Labelled share of the pool per round, in %.")]
    = budget_text(DEFAULT_BUDGETS),
    preset: Annotated[str, typer.Option("--preset", help=PRESET_HELP)] = DEFAULT_PRESET,
    steps: Annotated[int, typer.Option("--steps", help="The most training steps a round may take; a round "
                                       "trains `epochs` passes over its materials (--set epochs=300, "
                                       "min_steps=200; epochs=0: exactly this many).")] = DEFAULT_STEPS,
    seed: Annotated[int, typer.Option("--seed", help="Seed of training, cold start and random picks.")] = 0,
    warm_start: Annotated[bool, typer.Option("--warm-start", help="Start each round from the previous "
                                             "round's weights (default: from scratch, as the paper).")] = False,
    labels: Annotated[str, typer.Option("--labels", help="'catalog': every measured pool material trains; "
                                        "'campaign': only this campaign's measured requests (experiments).")]
    = "catalog",
    target_lbrdf: Annotated[Optional[float], typer.Option(
        "--target-lbrdf", help="Stop once every unmeasured scan's expected L_BRDF (σ_BRDF read by the round's "
                               "calibration) is below this (default: none).")] = None,
    min_improvement: Annotated[Optional[float], typer.Option(
        "--min-improvement", help="Stop once the test L_BRDF improves by less than this share over two rounds "
                                  f"(0: never by that rule; default {DEFAULTS['min_improvement']:g}).")] = None,
    options: Annotated[Optional[list[str]], typer.Option(
        "--set", help="Other setting KEY=VALUE: samples, tile, overlap (σ's tiles), maps_tile, maps_overlap "
                      "(the maps'), score_batch, thumb_side, map_side, "
                      "stopping=false (never stop before the last budget), "
                      "cold_start=typiclust (round 0 picks a typical scan per cluster, not at random), "
                      "strategy_params='{\"beta\": 1}' (the strategy's), "
                      "or train.KEY for the trainer (train.batch=4).")] = None,
    db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False,
) -> None:
    """Start an active-learning campaign (its first `round run` trains or asks for labels).

    Example: umat-al campaign create lab --strategy sigma_brdf --budgets 10,20,40,60,80,100 --target-lbrdf 0.2
    """
    from catalog.db import open_catalog
    from pipelines.campaigns import create_campaign, describe, get_campaign, parse_budgets
    from pipelines.recipe import parse_settings

    settings = _with_options(parse_settings(options or []), target_lbrdf=target_lbrdf,
                             min_improvement=min_improvement)
    with open_catalog(db, store) as cat:
        create_campaign(cat, name, strategy=strategy, budgets=parse_budgets(budgets), preset=preset, steps=steps,
                        seed=seed, warm_start=warm_start, labels=labels, settings=settings)
        with cat.session() as s:
            info = describe(s, get_campaign(s, name))
            split = split_summary(s)
    if as_json:
        console.print_json(json.dumps({**info.as_dict(), "test_split": split}))
    else:
        _say(f"campaign {info.name}: {info.strategy}, budgets {','.join(f'{b:g}' for b in info.budgets)}%, "
             f"{info.preset} × {info.steps} steps, seed {info.seed}"
             f"{', warm start' if info.warm_start else ''}; pool {info.pool}, {info.labeled} labelled; "
             f"{info.stop_rule}. Next: `umat-al round run --campaign {info.name}`")
    print_split(split, counts=not as_json)


def _with_options(settings: dict, **options: float | None) -> dict:
    """Campaign settings with the options that name one (--target-lbrdf): a value given both ways
    must agree."""
    from umat_al.errors import UmatError

    for key, value in options.items():
        if value is None:
            continue
        if key in settings and settings[key] != value:
            flag = "--" + key.replace("_", "-")
            raise UmatError(f"{flag} {value:g} and --set {key}={settings[key]!r} disagree; give one")
        settings[key] = value
    return settings


@campaigns.command("extend")
@user_errors
def campaign_extend(
    name: Annotated[str, typer.Argument(help="The campaign.")],
    budgets: Annotated[str, typer.Option("--budgets", help="Budgets to add after the last one, in % "
                                         "(e.g. 40,60).")],
    db: DbOption = None, store: StoreOption = None,
) -> None:
    """Add budgets to a campaign's schedule; a finished campaign goes on from its last round, which
    picks for the first new budget at the next `round run` (its scores are kept).

    Example: umat-al campaign extend lab --budgets 40,60
    """
    from catalog.db import open_catalog
    from pipelines.campaigns import parse_budgets
    from pipelines.rounds import extend

    with open_catalog(db, store) as cat:
        _say(extend(cat, name, parse_budgets(budgets)))


@campaigns.command("set")
@user_errors
def campaign_set(
    settings: Annotated[list[str], typer.Argument(help="KEY=VALUE, as `campaign create --set` takes them "
                                                       "(train.KEY for the trainer's).", show_default=False)],
    campaign: CampaignOption = None, db: DbOption = None, store: StoreOption = None,
) -> None:
    """Change settings of a campaign from its next step on (one stuck on a setting that cannot work
    goes on); refused, with the reason, where a round's meaning would change with them: the maps'
    tiles once a round is evaluated in them, σ's samples, tiles and pixels inside a round that has
    measured σ with them.

    Example: umat-al campaign set samples=8 train.batch=4 --campaign lab
    """
    from catalog.db import open_catalog
    from pipelines.campaign_settings import change_settings
    from pipelines.recipe import parse_settings

    changes = parse_settings(settings, given="setting ")
    with open_catalog(db, store) as cat:
        _say(change_settings(cat, campaign, changes))


@campaigns.command("list")
@user_errors
def campaign_list(db: DbOption = None, store: StoreOption = None, as_json: JsonOption = False) -> None:
    """List campaigns with their state, current round, budget, last test metrics and why one stopped.

    Example: umat-al campaign list --json
    """
    from catalog.db import open_catalog
    from pipelines.campaigns import list_campaigns

    with open_catalog(db, store) as cat:
        infos = list_campaigns(cat)
    if as_json:
        console.print_json(json.dumps([i.as_dict() for i in infos]))
        return
    if not infos:
        _say("no campaigns yet; create one with `umat-al campaign create NAME`")
        return
    rows = [[i.name, i.strategy, "—" if i.round is None else str(i.round), _num(i.budget),
             "stopped" if i.stopped else i.state,
             f"{i.labeled}/{i.pool}", _num((i.last_metrics or {}).get("l_brdf")),
             _num((i.last_metrics or {}).get("angular_deg"))] for i in infos]
    table = Table("campaign", "strategy", "round", "budget %", "state", "labelled", "L_BRDF", "angular °",
                  box=box.SIMPLE_HEAD)
    for row in rows:
        table.add_row(*row)
    _print_whole(table)
    for i in infos:
        if i.stopped:
            _say(f"{i.name}: {_stopped(i.stopped)}")


def _stopped(stop: dict) -> str:
    """Where and why a campaign's stopping rule stopped it, in one line."""
    return f"stopped by its rule at round {stop['round']} ({_num(stop['budget'])}%): {stop['why']}"


#: Exit codes a command already means something by (README, "Exit codes"): not for --exit-code-when-idle.
TAKEN_EXIT_CODES = {1: "fsck found a missing or corrupt file", 2: "bad input or usage", 3: "a catalog problem",
                    4: "a rejected import", EXIT_WRITE: "a file could not be written",
                    75: "another run holds the campaign"}


@rounds.command("run")
@user_errors
def round_run(campaign: CampaignOption = None, db: DbOption = None, store: StoreOption = None,
              as_json: JsonOption = False,
              idle_exit: Annotated[Optional[int], typer.Option(
                  "--exit-code-when-idle", metavar="N",
                  help="Exit with N (e.g. 10) when the run did nothing: the round waits for labels, or the "
                       "campaign is finished (default: 0, as when it did work).")] = None) -> None:
    """Do whatever the campaign's round needs now (train, score, select), then return; cron calls this.

    Safe to run twice, after a kill, and concurrently: a second process exits at once with code 75.
    Its log lines (stderr; stamped with time, level, campaign and round off a terminal) say what it
    does, training progress included.
    Example: umat-al round run --campaign lab --exit-code-when-idle 10
    """
    from catalog.db import open_catalog, where as shown_db
    from pipelines.rounds import run

    _check_idle_exit(idle_exit)
    with open_catalog(db, store) as cat, writes_into(cat.runs):
        log = PipelineLog(situate(*_current_round(cat, campaign)))
        log.debug(f"catalog {shown_db(cat.url)}, store {cat.store.root}, runs folder {cat.runs}")
        result = run(cat, campaign, log=log.line, progress=training_progress())
    if as_json:
        console.print_json(json.dumps(result.as_dict()))
    else:
        _say_where(result)
    if idle_exit is not None and not result.actions:
        raise typer.Exit(idle_exit)


def _check_idle_exit(code: int | None) -> None:
    """Refuse an --exit-code-when-idle that cannot be told from another outcome, before any work."""
    from umat_al.errors import UmatError

    if code is None:
        return
    if not 0 <= code <= 125:
        raise UmatError(f"--exit-code-when-idle {code}: expected an exit code from 0 to 125")
    if code in TAKEN_EXIT_CODES:
        raise UmatError(f"--exit-code-when-idle {code}: {code} already means {TAKEN_EXIT_CODES[code]}; "
                        f"choose another (e.g. 10)")


def _current_round(cat, campaign: str | None) -> tuple[str, int | None]:
    """(the campaign's name, its current round's index or None): what the log lines are about
    until the pipeline's messages name another round."""
    from pipelines.campaigns import current_round, get_campaign

    with cat.session() as s:
        camp = get_campaign(s, campaign)
        rnd = current_round(s, camp)
        return camp.name, rnd.index if rnd is not None else None


def _say_where(result) -> None:
    """The line `round run` ends with: where the campaign stands, and what it waits for."""
    where = f"campaign {result.campaign}: round {result.round} {result.state}"
    if result.stopped:
        _say(f"{where}; {_stopped(result.stopped)}; nothing more to do (`umat-al report --campaign "
             f"{result.campaign}`; to measure on, start another campaign)")
    elif result.finished:
        _say(f"{where}; the campaign is finished (`umat-al report --campaign {result.campaign}`)")
    elif result.waiting_for:
        shown = ", ".join(result.waiting_for[:12]) + (" …" if len(result.waiting_for) > 12 else "")
        _say(f"{where}; waiting for {len(result.waiting_for)} measurement(s): {shown} "
                      f"(`umat-al next` lists them; import them or `umat-al skip CODE --reason …`)")
    else:
        _say(where + ("" if result.actions else "; nothing to do"))


@rounds.command("status")
@user_errors
def round_status(campaign: CampaignOption = None, db: DbOption = None, store: StoreOption = None,
                 as_json: JsonOption = False) -> None:
    """Show a campaign's rounds, the current state, what it waits for, and who holds its lease.

    Example: umat-al round status --campaign lab --json
    """
    from catalog.db import open_catalog
    from pipelines.progress import lease_live, progress_line
    from pipelines.rounds import status

    with open_catalog(db, store) as cat:
        st = status(cat, campaign)
    if as_json:
        console.print_json(json.dumps(st))
        return
    if st["rounds"]:
        _print_rounds(st["rounds"])
    sel = st["selections"]
    where = (f"round {st['round']} {st['state']}{' (finished)' if st['campaign_done'] else ''}"
             if st["round"] is not None else "no round yet (the first `umat-al round run` starts round 0)")
    _say(f"campaign {st['campaign']}: {where}; labelled {st['labeled']}/{st['pool']}; "
         f"requests {sel['requested']} open, {sel['measured']} measured, {sel['skipped']} skipped")
    if st["training_progress"]:
        _say(progress_line(st["training_progress"], running=lease_live(st["lease"])))
    _say(_stopped(st["stopped"]) if st["stopped"] else f"stopping rule: {st['stop_rule']}")
    if st["lease"]["holder"]:
        _say(f"lease: {st['lease']['holder']} since {st['lease']['since']} "
             f"(expires {st['lease']['expires']})")
    if st["error"]:
        console.print(labelled("last error:", "red", st["error"]), soft_wrap=True)


def _print_rounds(rounds: list[dict]) -> None:
    table = Table("round", "budget %", "strategy", "state", "trained on", "L_BRDF", "angular °", "train s",
                  box=box.SIMPLE_HEAD)
    for r in rounds:
        table.add_row(str(r["index"]), _num(r["budget"]), r["strategy"], r["state"],
                      "—" if r["n_train"] is None else str(r["n_train"]), _num(r["l_brdf"]),
                      _num(r["angular_deg"]), _num(r["timings"].get("train_s"), 3))
    _print_whole(table)


@app.command("next")
@user_errors
def next_(campaign: CampaignOption = None,
          k: Annotated[Optional[int], typer.Option("--k", "-k", help="Show only the first K.")] = None,
          fmt: Annotated[str, typer.Option("--format", help="table, csv or json.")] = "table",
          db: DbOption = None, store: StoreOption = None) -> None:
    """The worklist: which swatches to measure next, why, and a thumbnail of each with its σ_BRDF map.

    Example: umat-al next --k 10 --format csv > worklist.csv
    """
    from catalog.db import open_catalog
    from pipelines.rounds import worklist, worklist_csv
    from umat_al.errors import UmatError

    if fmt not in ("table", "csv", "json"):
        raise UmatError(f"--format {fmt!r}: expected table, csv or json")
    with open_catalog(db, store) as cat:
        name, items = worklist(cat, campaign, k=k)
    if fmt == "json":
        console.print_json(json.dumps([i.as_dict() for i in items]))
        return
    if fmt == "csv":
        sys.stdout.write(worklist_csv(items))
        return
    if not items:
        _say(f"campaign {name}: nothing requested now (`umat-al round status` says why)")
        return
    # Thumbnails are THUMBS/CODE.png: one folder, named under the table, leaves the reasons room.
    folders = {str(Path(i.thumbnail).parent) for i in items if i.thumbnail}
    shared = folders.pop() if len(folders) == 1 and all(i.thumbnail for i in items) else None
    calibrated = any(i.expected_l_brdf is not None for i in items)
    notes = [f"thumbnails (scan | σ_BRDF map): {Path(shared) / 'CODE.png'}" if shared else "",
             "expected L_BRDF: σ_BRDF read by its round's calibration (80% interval)" if calibrated else
             "no expected L_BRDF: the round had too few validation materials to calibrate σ_BRDF"
             if any(i.sigma_brdf is not None for i in items) else ""]  # a cold start has no model to read
    table = Table("rank", _name("code", [i.code for i in items]), "family", "σ_BRDF",
                  *(["expected L_BRDF"] if calibrated else []), "why", *([] if shared else ["thumbnail"]),
                  title=f"campaign {name}: measure next", caption="\n".join(n for n in notes if n))
    for i in items:
        expected = ([] if not calibrated else ["—" if i.expected_l_brdf is None else
                    f"{i.expected_l_brdf:.3g} ({i.expected_low:.3g}–{i.expected_high:.3g})"])
        table.add_row(str(i.rank), i.code, i.family, _num(i.sigma_brdf), *expected, i.reason,
                      *([] if shared else [i.thumbnail or "—"]))
    console.print(table)


@app.command("skip")
@user_errors
def skip_(code: Annotated[str, typer.Argument(help="Material code on the worklist.")],
          reason: Annotated[str, typer.Option("--reason", help="Why it cannot be measured.")],
          campaign: CampaignOption = None, db: DbOption = None, store: StoreOption = None) -> None:
    """Mark a requested swatch as not measurable; the next round picks a replacement.

    Example: umat-al skip S0042 --reason "too thick for the sample holder"
    """
    from catalog.db import open_catalog
    from pipelines.rounds import skip

    with open_catalog(db, store) as cat:
        name = skip(cat, code, reason=reason, campaign=campaign)
    _say(f"campaign {name}: {code} skipped ({reason.strip()}); the next round picks a replacement")


@app.command("simulate-lab")
@user_errors
def simulate_lab_(library: Annotated[Path, typer.Option("--library", help="Library folder with manifest.csv.")],
                  campaign: CampaignOption = None, db: DbOption = None, store: StoreOption = None,
                  as_json: JsonOption = False) -> None:
    """Import from a library folder the measurements of exactly the materials now requested.

    Example: umat-al simulate-lab --library demo/library --campaign demo
    """
    from catalog.db import open_catalog
    from pipelines.simulate_lab import simulate_lab

    with open_catalog(db, store) as cat:
        summary = simulate_lab(cat, library, campaign=campaign)
    if as_json:
        console.print_json(json.dumps(summary.as_dict()))
        return
    if not summary.requested:
        _say(f"campaign {summary.campaign}: nothing requested; nothing imported")
        return
    _say(f"campaign {summary.campaign}: measured {len(summary.imported)} requested material(s)"
                  + (f", {len(summary.already_measured)} already in the catalog" if summary.already_measured
                     else "") + "; next: `umat-al round run`")
