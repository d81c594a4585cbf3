"""The paper's active-learning experiment (§6.5): one campaign per strategy and seed, one comparison.

`run_experiment` imports a library (every scan, and the measurements of the test split only),
creates one campaign per (strategy, seed) with the same budgets, preset and steps, and drives
them round by round with the simulated gonioreflectometer (`pipelines.simulate_lab`), taking
the campaigns in turns (a round of each per turn) so that, if it is stopped (or `turns` says
when), every one has reached about the same budget.  All campaigns share one catalog with
`labels="campaign"`: a campaign trains only on the materials it requested itself (see
`pipelines.campaigns`), so a measurement revealed for one strategy never leaks into another's.

Seeds.  Every campaign of a seed has that seed, so its cold start is the same seeded,
family-stratified pick for every strategy (the comparison checks it), and a round that trains
on the very same materials as a round of another strategy of that seed (the first round, on
the cold start; the last, on the whole pool) reuses that round's model instead of training
it again (`pipelines.shared_models`).  With one seed the campaigns are named
`<name>-<strategy>` (as before seeds existed), with several `<name>-<strategy>-s<seed>`.
Each campaign records the experiment's name and seeds in its settings (`"experiment"`), so a
run with other seeds for an existing experiment is refused.

The campaigns are not judged by the stopping rule (setting `stopping` false, unless `--set`
says otherwise): every strategy reaches every budget, and the comparison says, post hoc, where
the rule would have stopped each one.

Records.  The experiment records every round as it goes in its records folder in the repository
(`experiments/NAME`, `pipelines.experiment_records`; `pipelines.experiment_sync`).  Before
anything trains, a run checks them against its settings, its code and its library
(`pipelines.experiment_checks`, which also writes a missing synthetic library again), and
rebuilds from them every campaign the catalog lacks (`pipelines.experiment_restore`): a fresh
clone, with no catalog, library or runs folder, carries on where the records stop.

Run again, it carries on where it stopped (finished rounds are not redone) and rewrites the
comparison report: `runs_dir(cat)/experiment-<name>/experiment_report.html` and `.json`
(`pipelines.comparison`).
"""

from __future__ import annotations

import csv
import json
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from rich.console import Console
from sqlalchemy import select

from catalog.db import Catalog, init_catalog, shown
from catalog.models import Campaign, Material, Measurement, Round
from pipelines import shared_models
from pipelines.campaigns import DEFAULT_STEPS, create_campaign, is_finished
from pipelines.comparison import Unit, write_report
from pipelines.experiment_checks import check_code, check_library, check_settings
from pipelines.experiment_config import (CAMPAIGN_SETTINGS, EXPERIMENT_KEY, ExperimentConfig, ExperimentMismatch,
                                         check_config, check_seeds, differences, manifest_of, parse_seeds,
                                         seeds_text)
from pipelines.experiment_config import extends as _extends, have as _have, wanted as _wanted
from pipelines.experiment_records import BadRecords, Records
from pipelines.experiment_restore import restore, restore_split
from pipelines.experiment_sync import Provenance, campaign_entry, sync
from pipelines.experiment_workers import deal, run_workers, worker_config
from pipelines.importing import import_measurements, import_scans
from pipelines.provenance import commit, numbers_code
from pipelines.rounds import extend as extend_campaign, run as run_rounds
from pipelines.simulate_lab import simulate_lab
from umat_al.errors import UmatError
from umat_al.strategies import STRATEGIES

__all__ = ["CAMPAIGN_SETTINGS", "EXPERIMENT_KEY", "ExperimentConfig", "ExperimentMismatch", "ExperimentResult",
           "check_seeds", "deal", "import_library", "parse_seeds", "recorded_seeds", "run_experiment"]

Log = Callable[[str], None]
BASELINE = "random"


@dataclass
class ExperimentResult:
    """Where the comparison report and the records are, and what the report concluded."""

    html: Path
    json: Path
    url: str  # the catalog's, as it may be shown (password hidden)
    finished: bool
    beats_random: dict[str, Any] | None
    records: Path | None = None
    turns: int | None = None  # the turns this run stopped after (None: it ran until nothing was left)


def import_library(cat: Catalog, library: Path, *, log: Log, test_split: list[str] | None = None,
                   where: Path | None = None) -> dict[str, int]:
    """Every scan of the library, and the measurements of the test split (what rounds are judged on).

    `test_split`: the test split the records (`where`) hold, given to materials created now."""
    manifest = manifest_of(library)
    scans = import_scans(cat, manifest=manifest, actor="experiment")
    with open(manifest, newline="", encoding="utf-8") as fh:
        rows = {r["code"].strip(): r for r in csv.DictReader(fh)}
    if test_split is not None:
        restore_split(cat, test_split, set(scans.added), where)
    with cat.session() as s:
        mats = dict(s.execute(select(Material.code, Material.split)).all())
        measured = set(s.scalars(select(Material.code).join(Measurement)))
    strangers = sorted(set(mats) - set(rows))
    if strangers:
        raise ExperimentMismatch(f"{shown(cat.url)}: the catalog holds {len(strangers)} material(s) that are not in "
                                 f"{manifest} (e.g. {', '.join(strangers[:5])}); run the experiment on its own "
                                 f"catalog (--db experiment.db)")
    test = sorted(c for c, split in mats.items() if split == "test")
    if not test:
        raise UmatError(f"{manifest}: the test split is empty ({len(mats)} materials; a family needs about 5 "
                        f"or more for one to be held out); use a larger library")
    todo = [c for c in test if c not in measured]
    if todo:
        paths = [manifest.parent / rows[c]["maps"].strip() for c in todo]
        import_measurements(cat, paths, manifest=manifest, instrument="library (test split)", actor="experiment")
    log(f"library {library}: {len(scans.added)} scans imported ({len(scans.present)} already there); "
        f"{len(mats) - len(test)} pool and {len(test)} test materials")
    return {"pool": len(mats) - len(test), "test": len(test)}


# --- the campaigns -------------------------------------------------------------------------------

def recorded_seeds(cat: Catalog, experiment: str) -> list[int] | None:
    """The seeds an existing experiment was run with (None: no campaign of it yet).

    Read from the campaigns' `"experiment"` setting; a campaign made before seeds existed
    (named `<experiment>-<strategy>`, without that setting) records its one seed.
    """
    legacy = {f"{experiment}-{strategy}" for strategy in STRATEGIES}
    found: list[list[int]] = []
    with cat.session() as s:
        for camp in s.scalars(select(Campaign).order_by(Campaign.id)):
            record = (camp.settings or {}).get(EXPERIMENT_KEY)
            if isinstance(record, dict) and record.get("name") == experiment:
                found.append([int(x) for x in record.get("seeds", [])])
            elif record is None and camp.name in legacy and (camp.settings or {}).get("labels") == "campaign":
                found.append([camp.seed])
    if not found:
        return None
    if any(seeds != found[0] for seeds in found):
        raise ExperimentMismatch(f"experiment {experiment}: its campaigns record different seeds "
                                 f"({'; '.join(seeds_text(x) for x in found)}); pick another --name or --db")
    return found[0]


def _check_seeds_unchanged(cat: Catalog, config: ExperimentConfig) -> None:
    """Refuse to carry on an existing experiment with other seeds."""
    have = recorded_seeds(cat, config.experiment)
    if have is not None and have != config.seed_list:
        raise ExperimentMismatch(f"experiment {config.experiment} was run with {seeds_text(have)} "
                                 f"(asked: {seeds_text(config.seed_list)}); run again with {seeds_text(have)} "
                                 f"to carry on, or pick another --name or --db for other seeds")


def _campaigns(cat: Catalog, config: ExperimentConfig, steps: int, *, log: Log,
               recorded: dict[str, dict] | None = None) -> list[Unit]:
    """One campaign per (strategy, seed), created (with the settings `recorded` holds for it, where the
    records have it) or, when re-run, checked to be the same experiment."""
    _check_seeds_unchanged(cat, config)
    units = config.all_units()
    for unit in units:
        want = _wanted(config, steps, unit.seed)
        with cat.session() as s:
            camp = s.scalar(select(Campaign).where(Campaign.name == unit.campaign))
            have = None if camp is None else _have(camp, want)
            strategy = None if camp is None else camp.strategy
        entry = (recorded or {}).get(unit.campaign)
        if camp is None:
            settings = {k: v for k, v in entry["settings"].items() if k != "labels"} if entry else \
                {**CAMPAIGN_SETTINGS, **config.settings, EXPERIMENT_KEY: want["settings"][EXPERIMENT_KEY]}
            create_campaign(cat, unit.campaign, strategy=unit.strategy, budgets=config.budgets,
                            preset=config.preset, steps=steps, seed=unit.seed, labels="campaign",
                            warm_start=bool(entry.get("warm_start")) if entry else config.warm_start,
                            settings=settings, actor="experiment")
            log(f"campaign {unit.campaign}: created ({unit.strategy}, seed {unit.seed})"
                + (", with its recorded settings" if entry else ""))
        elif _extends(have, want) and strategy == unit.strategy:
            more = want["budgets"][len(have["budgets"]):]
            log(extend_campaign(cat, unit.campaign, more, actor="experiment"))
            _record_campaign_settings(cat, unit.campaign)
        elif have != want or strategy != unit.strategy:
            differ = differences(have, want)
            raise ExperimentMismatch(f"campaign {unit.campaign} exists with other settings: {differ or strategy}; "
                                     f"re-run with the same settings to carry on, or pick another --name or --db")
        else:
            _record_campaign_settings(cat, unit.campaign)
    return units


def _record_campaign_settings(cat: Catalog, name: str) -> None:
    """Write CAMPAIGN_SETTINGS into a campaign made before them (e.g. before the stopping rule),
    so that its rounds, not only the comparison of settings, run as the experiment's do."""
    with cat.transaction(actor="experiment") as tx:
        camp = tx.session.scalar(select(Campaign).where(Campaign.name == name))
        missing = {k: v for k, v in CAMPAIGN_SETTINGS.items() if k not in (camp.settings or {})}
        if missing:
            camp.settings = {**(camp.settings or {}), **missing}
            tx.event("campaign.settings", name, **missing)


def _finished(cat: Catalog, name: str) -> bool:
    """Whether the campaign has done the round of its last budget (or its stopping rule stopped it)."""
    with cat.session() as s:
        camp = s.scalar(select(Campaign).where(Campaign.name == name))
        last = s.scalar(select(Round).where(Round.campaign_id == camp.id).order_by(Round.index.desc()).limit(1))
        return is_finished(camp, last)


# --- the records -------------------------------------------------------------------------------------

def _preflight(config: ExperimentConfig, records: Records, steps: int, *,
               log: Log) -> tuple[Provenance, dict | None]:
    """The checks against the records, before anything is written but a missing library; the provenance
    every record of this run carries, and experiment.json's data (None for a new experiment)."""
    exp = records.experiment()
    if exp is None and records.campaigns():
        raise BadRecords(f"{records.experiment_file}: missing beside the round records in {records.root}; restore "
                         f"it from git (git checkout -- {records.experiment_file}) or give another --records")
    if exp is not None:
        check_settings(records, exp, config, steps)
    made, code = commit(), numbers_code()
    check_code(records, config, made, code)
    library = check_library(records, exp, config, log=log)
    return Provenance(config.experiment, made, code, library), exp


def _worker_provenance(config: ExperimentConfig, records: Records) -> Provenance:
    """A worker's provenance: the library as its parent checked it (experiment.json)."""
    library = (records.experiment() or {}).get("library") or {}
    return Provenance(config.experiment, commit(), numbers_code(),
                      {"synth": library.get("synth"), "sha256": library.get("sha256")})


def _record_experiment(cat: Catalog, records: Records, exp: dict | None, prov: Provenance,
                       config: ExperimentConfig) -> None:
    """experiment.json, new, or grown by new campaigns and budgets (what it held is kept: earlier
    budgets in its history)."""
    with cat.session() as s:
        now = {c.name: campaign_entry(c) for c in s.scalars(select(Campaign).where(
            Campaign.name.in_([u.campaign for u in config.all_units()])))}
        test = sorted(s.scalars(select(Material.code).where(Material.split == "test")))
        pool = len(list(s.scalars(select(Material.id).where(Material.split == "pool"))))
    old = (exp or {}).get("campaigns") or {}
    history = list((exp or {}).get("history") or [])
    history += [{"campaign": n, "budgets": old[n]["budgets"], "commit": prov.commit}
                for n in old if n in now and now[n]["budgets"] != old[n]["budgets"]]
    data = {"experiment": prov.experiment, "seeds": config.seed_list,
            "library": {**prov.library, "test_split": (exp or {}).get("library", {}).get("test_split", test),
                        "pool": pool},
            "began": (exp or {}).get("began") or {"commit": prov.commit, "code": prov.code},
            "campaigns": {**old, **now}, "history": history}
    if exp is None or {k: exp.get(k) for k in data} != data:
        records.write_experiment(data)


# --- driving the rounds ----------------------------------------------------------------------------

def _advance(cat: Catalog, name: str, library: Path, *, log: Log) -> bool:
    """One round of one campaign: run it until it waits for labels, then measure them. True if finished."""
    result = run_rounds(cat, name, log=lambda line: log(f"{name}: {line}"))
    if result.finished:
        return True
    lab = simulate_lab(cat, library, campaign=name, actor="experiment")
    if not lab.requested and result.waiting_for:
        # Another process measured the same materials for its own strategy in the meantime (the
        # cold start is the same for all): importing them marked this campaign's requests too.
        log(f"{name}: its {len(result.waiting_for)} requests were measured meanwhile")
        return False
    if not lab.requested:
        raise UmatError(f"campaign {name}: round {result.round} is {result.state} and requests nothing; "
                        f"see `umat-al round status --campaign {name}`")
    log(f"{name}: measured {len(lab.requested)} requested materials "
        f"({len(lab.imported)} new to the catalog, {len(lab.already_measured)} measured for another strategy)")
    return False


def _turn(cat: Catalog, todo: list[str], siblings: dict[str, list[str]], library: Path, *, log: Log,
          after: Callable[[str], None] = lambda _: None) -> list[str]:
    """Every campaign of `todo` one round (`after` each: its records); returns those not finished.

    Before its round, a campaign adopts the models of its siblings (same seed) that trained on
    the very materials it is about to train on (`shared_models.reuse`).  One whose next model
    a sibling is training right now, in another process, goes last and waits for it.
    """
    later = [n for n in todo if shared_models.being_trained(cat, n, siblings[n])]
    finished = set()
    for name in [n for n in todo if n not in later] + later:
        shared_models.reuse(cat, name, siblings[name], wait=name in later, log=log)
        if _advance(cat, name, library, log=log):
            finished.add(name)
        after(name)
    return [n for n in todo if n not in finished]


def _siblings(units: list[Unit]) -> dict[str, list[str]]:
    """Each campaign's campaigns of the same seed (the ones whose models it may reuse)."""
    return {u.campaign: [v.campaign for v in units if v.seed == u.seed and v.campaign != u.campaign] for u in units}


def run_experiment(config: ExperimentConfig, *, log: Log = lambda _: None, jobs: int = 1,
                   report: bool = True) -> ExperimentResult | None:
    """Check the records, import, create (or rebuild from the records), drive every campaign to its
    last budget (or for `config.turns` turns), recording each round, and write the comparison report.

    `jobs` > 1 drives the campaigns in that many worker processes (the campaigns dealt out
    among them, one torch thread each), which share nothing but the catalog; the rounds are
    the same as with one process.  `report=False` (the workers) writes no comparison report.
    """
    check_config(config)
    if jobs < 1:
        raise UmatError(f"--jobs {jobs}: expected 1 or more worker processes")
    library, records, steps = Path(config.library), Records(config.records_root), config.steps or DEFAULT_STEPS
    worker = config.units is not None
    prov, exp = (_worker_provenance(config, records), None) if worker else _preflight(config, records, steps, log=log)
    cat = init_catalog(config.db or f"experiment-{config.experiment}.db")
    try:
        split = None if worker or exp is None else exp["library"]["test_split"]
        import_library(cat, library, log=log, test_split=split, where=records.experiment_file)
        units = _campaigns(cat, config, steps, log=log, recorded=None if exp is None else exp.get("campaigns"))
        if not worker:
            restore(cat, records, [u.campaign for u in units], manifest_of(library), log=log)
            _record_experiment(cat, records, exp, prov, config)

        def record(name: str) -> None:
            sync(cat, records, name, prov, log=log)

        for unit in config.driven():
            record(unit.campaign)
        siblings = _siblings(units)
        todo = [u.campaign for u in config.driven() if not _finished(cat, u.campaign)]
        turns = 0
        if jobs > 1 and len(todo) > 1:
            run_workers(config, cat.url, [u for u in config.driven() if u.campaign in todo], jobs, log=log)
            for unit in units:
                record(unit.campaign)
            todo = []
        while todo and (config.turns is None or turns < config.turns):  # every campaign one round, then the next
            todo = _turn(cat, todo, siblings, library, log=log, after=record)
            turns += 1
            if report:
                write_report(cat, config.experiment, units)  # partial results after every turn
        if todo:
            log(f"stopped after {turns} turns (--turns {config.turns}); run the same command again to carry on")
        if not report:
            return None
        html, data = write_report(cat, config.experiment, units)
        return ExperimentResult(html=html, json=html.with_suffix(".json"), url=shown(cat.url),
                                finished=all(_finished(cat, u.campaign) for u in units),
                                beats_random=data["beats_random"], records=records.root,
                                turns=turns if todo else None)
    finally:
        cat.close()


def _worker(argv: list[str]) -> int:
    """A worker of `run_experiment(jobs=N)`: drive the given campaigns, write no report."""
    console = Console(stderr=True)
    try:
        run_experiment(worker_config(json.loads(argv[0])),
                       log=lambda line: console.print(line, highlight=False, soft_wrap=True), report=False)
    except UmatError as e:
        console.print(f"error: {e}", highlight=False, soft_wrap=True)
        return e.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(_worker(sys.argv[1:]))
