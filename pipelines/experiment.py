"""The paper's active-learning experiment (§6.5): one campaign per strategy and seed, one comparison.

`run_experiment` imports a library (every scan, and the measurements of the test split only),
creates one campaign per (strategy, seed) with the same budgets, preset and steps, and drives
them round by round with the simulated gonioreflectometer (`pipelines.simulate_lab`), taking
the campaigns in turn so that, if it is stopped, every one has reached about the same budget.
All campaigns share one catalog with `labels="campaign"`: a campaign trains only on the
materials it requested itself (see `pipelines.campaigns`), so a measurement revealed for one
strategy never leaks into another's training set.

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

Run again, it carries on where it stopped (finished rounds are not redone) and rewrites the
comparison report: `runs_dir(cat)/experiment-<name>/experiment_report.html` and `.json`
(`pipelines.comparison`).
"""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from rich.console import Console
from sqlalchemy import select

from catalog.db import Catalog, init_catalog, shown
from catalog.errors import BadName
from catalog.names import check_campaign_name
from catalog.models import Campaign, Material, Measurement, Round
from pipelines import shared_models
from pipelines.campaigns import (DEFAULT_BUDGETS, DEFAULT_PRESET, DEFAULT_STEPS, check_budgets, create_campaign,
                                 is_finished)
from pipelines.comparison import Unit, write_report
from pipelines.importing import import_measurements, import_scans
from pipelines.recipe import AT_CREATION
from pipelines.rounds import extend as extend_campaign, run as run_rounds
from pipelines.simulate_lab import simulate_lab
from umat_al.errors import BadManifest, UmatError
from umat_al.strategies import PAPER_STRATEGIES, STRATEGIES, check_campaign_strategy

Log = Callable[[str], None]
BASELINE = "random"
#: The key of Campaign.settings that says which experiment (name, seeds) a campaign belongs to.
EXPERIMENT_KEY = "experiment"
#: What an experiment's campaigns have unless its settings say otherwise: run every budget (the
#: comparison says where the stopping rule would have stopped them).
CAMPAIGN_SETTINGS = {"stopping": False}
#: The environment variable that gives a worker process its catalog's URL.
WORKER_DB = "UMAT_AL_EXPERIMENT_DB"


class ExperimentMismatch(UmatError):
    """An experiment of that name exists with other settings (or the catalog holds other materials)."""


def parse_seeds(text: str) -> list[int]:
    """'0,1,2' -> [0, 1, 2], checked by `check_seeds`."""
    items = [v.strip() for v in text.split(",")]
    if not any(items):
        raise UmatError(f"--seeds {text!r}: give at least one seed, comma-separated (--seeds 0,1,2)")
    try:
        seeds = [int(v) for v in items if v]
    except ValueError:
        raise UmatError(f"--seeds {text!r}: expected comma-separated whole numbers like 0,1,2") from None
    return check_seeds(seeds)


def check_seeds(seeds: list[int]) -> list[int]:
    """The seeds of an experiment: at least one, none negative, none twice."""
    shown = ",".join(str(s) for s in seeds)
    if not seeds:
        raise UmatError("--seeds: the list is empty; give at least one seed (--seeds 0,1,2)")
    negative = [s for s in seeds if s < 0]
    if negative:
        raise UmatError(f"--seeds {shown}: {negative[0]} is negative; seeds are whole numbers >= 0")
    twice = sorted({s for s in seeds if seeds.count(s) > 1})
    if twice:
        raise UmatError(f"--seeds {shown}: seed {twice[0]} is given twice; each seed runs every strategy "
                        f"once, so give each seed once")
    return list(seeds)


@dataclass
class ExperimentConfig:
    """Everything an experiment is run with (what `umat-al experiment` parses)."""

    library: Path
    strategies: list[str] = field(default_factory=lambda: list(PAPER_STRATEGIES))
    budgets: list[float] = field(default_factory=lambda: list(DEFAULT_BUDGETS))
    preset: str = DEFAULT_PRESET
    steps: int | None = None
    seed: int = 0
    seeds: list[int] | None = None  # every strategy with each of these seeds (checked); None: [seed]
    name: str | None = None
    db: str | None = None          # default: ./experiment-<name>.db
    settings: dict[str, Any] = field(default_factory=dict)  # Campaign.settings (samples, train.batch, …)
    units: list[tuple[str, int]] | None = None  # the (strategy, seed) campaigns this process drives; None: all

    @property
    def experiment(self) -> str:
        """The experiment's name: --name, else the library folder's."""
        return self.name or Path(self.library).resolve().name

    @property
    def seed_list(self) -> list[int]:
        """The experiment's seeds, in increasing order (the order given does not matter)."""
        return sorted(self.seeds) if self.seeds is not None else [self.seed]

    def campaign(self, strategy: str, seed: int | None = None) -> str:
        """The campaign of `strategy` with `seed`: `<name>-<strategy>`, and `-s<seed>` with several seeds."""
        seeds = self.seed_list
        seed = seeds[0] if seed is None else seed
        return f"{self.experiment}-{strategy}" if len(seeds) == 1 else f"{self.experiment}-{strategy}-s{seed}"

    def all_units(self) -> list[Unit]:
        """Every (strategy, seed) campaign, seed by seed: the order rounds are taken in."""
        return [Unit(strategy, seed, self.campaign(strategy, seed))
                for seed in self.seed_list for strategy in self.strategies]

    def driven(self) -> list[Unit]:
        """The campaigns this process drives: all, or a worker's share."""
        if self.units is None:
            return self.all_units()
        mine = {(str(st), int(seed)) for st, seed in self.units}
        return [u for u in self.all_units() if (u.strategy, u.seed) in mine]


@dataclass
class ExperimentResult:
    """Where the comparison report is, and what it concluded."""

    html: Path
    json: Path
    url: str  # the catalog's, as it may be shown (password hidden)
    finished: bool
    beats_random: dict[str, Any] | None


def _manifest(library: Path) -> Path:
    """The library's manifest.csv (BadManifest, with how to make one, where there is none)."""
    manifest = library / "manifest.csv" if library.is_dir() else library
    if not manifest.is_file():
        raise BadManifest(f"{manifest}: no such manifest; --library is a folder with manifest.csv "
                          f"(make one with `umat-al synth --out DIR`)")
    return manifest


def _check(config: ExperimentConfig) -> None:
    """Refuse settings that cannot work, before anything is written."""
    if not config.strategies:
        raise UmatError("give at least one strategy (--strategies sigma_brdf,random)")
    if len(set(config.strategies)) != len(config.strategies):
        raise UmatError(f"--strategies {','.join(config.strategies)}: a strategy is named twice")
    for name in config.strategies:
        check_campaign_strategy(name)  # UnknownStrategy lists the known ones
    check_budgets(config.budgets)
    check_seeds(list(config.seeds) if config.seeds is not None else [config.seed])
    try:  # the name makes its campaigns' names and folders, and the default ./experiment-NAME.db
        check_campaign_name(config.experiment, "experiment name")
        for unit in config.all_units():
            check_campaign_name(unit.campaign)
    except BadName as e:
        raise BadName(f"{e}" + ("" if config.name else "; the name is the library folder's: pass --name NAME")) \
            from None


def import_library(cat: Catalog, library: Path, *, log: Log) -> dict[str, int]:
    """Every scan of the library, and the measurements of the test split (what rounds are judged on)."""
    manifest = _manifest(library)
    scans = import_scans(cat, manifest=manifest, actor="experiment")
    with open(manifest, newline="", encoding="utf-8") as fh:
        rows = {r["code"].strip(): r for r in csv.DictReader(fh)}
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

def _seeds_text(seeds: list[int]) -> str:
    """Seeds as the command line gives them: `--seed 3` or `--seeds 0,1,2`."""
    return f"--seed {seeds[0]}" if len(seeds) == 1 else f"--seeds {','.join(str(s) for s in seeds)}"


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
                                 f"({'; '.join(_seeds_text(x) for x in found)}); pick another --name or --db")
    return found[0]


def _check_seeds_unchanged(cat: Catalog, config: ExperimentConfig) -> None:
    """Refuse to carry on an existing experiment with other seeds."""
    have = recorded_seeds(cat, config.experiment)
    if have is not None and have != config.seed_list:
        raise ExperimentMismatch(f"experiment {config.experiment} was run with {_seeds_text(have)} "
                                 f"(asked: {_seeds_text(config.seed_list)}); run again with {_seeds_text(have)} "
                                 f"to carry on, or pick another --name or --db for other seeds")


def _wanted(config: ExperimentConfig, steps: int, seed: int) -> dict[str, Any]:
    """The settings a campaign of this experiment with `seed` has (what a re-run compares)."""
    record = {"name": config.experiment, "seeds": config.seed_list}
    return {"budgets": [float(b) for b in config.budgets], "preset": config.preset, "steps": steps, "seed": seed,
            "settings": {"labels": "campaign", **CAMPAIGN_SETTINGS, **config.settings, EXPERIMENT_KEY: record}}


def _have(camp: Campaign, want: dict[str, Any]) -> dict[str, Any]:
    """An existing campaign's settings, in `_wanted`'s form."""
    settings = dict(camp.settings or {})
    if EXPERIMENT_KEY not in settings and len(want["settings"][EXPERIMENT_KEY]["seeds"]) == 1:
        settings[EXPERIMENT_KEY] = want["settings"][EXPERIMENT_KEY]  # made before seeds were recorded
    for key, value in CAMPAIGN_SETTINGS.items():  # made before the stopping rule: never judged by it
        settings.setdefault(key, value)
    for key in AT_CREATION.keys() - want["settings"].keys():  # what its creation recorded unasked: not
        settings.pop(key, None)                              # the experiment's choice (DEFAULTS before)
    return {"budgets": [float(b) for b in camp.budgets], "preset": camp.preset, "steps": camp.steps,
            "seed": camp.seed, "settings": settings}


def _extends(have: dict[str, Any], want: dict[str, Any]) -> bool:
    """Whether `want` is `have` with budgets added after its last: the experiment carried further."""
    old, new = have["budgets"], want["budgets"]
    return len(new) > len(old) and new[:len(old)] == old and {**have, "budgets": new} == want


def _campaigns(cat: Catalog, config: ExperimentConfig, steps: int, *, log: Log) -> list[Unit]:
    """One campaign per (strategy, seed), created or (when re-run) checked to be the same experiment."""
    _check_seeds_unchanged(cat, config)
    units = config.all_units()
    for unit in units:
        want = _wanted(config, steps, unit.seed)
        with cat.session() as s:
            camp = s.scalar(select(Campaign).where(Campaign.name == unit.campaign))
            have = None if camp is None else _have(camp, want)
            strategy = None if camp is None else camp.strategy
        if camp is None:
            create_campaign(cat, unit.campaign, strategy=unit.strategy, budgets=config.budgets,
                            preset=config.preset, steps=steps, seed=unit.seed, labels="campaign",
                            settings={**CAMPAIGN_SETTINGS, **config.settings,
                                      EXPERIMENT_KEY: want["settings"][EXPERIMENT_KEY]},
                            actor="experiment")
            log(f"campaign {unit.campaign}: created ({unit.strategy}, seed {unit.seed})")
        elif _extends(have, want) and strategy == unit.strategy:
            more = want["budgets"][len(have["budgets"]):]
            log(extend_campaign(cat, unit.campaign, more, actor="experiment"))
            _record_campaign_settings(cat, unit.campaign)
        elif have != want or strategy != unit.strategy:
            differ = ", ".join(f"{k} {have[k]} (asked: {want[k]})" for k in want if have[k] != want[k])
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


def _turn(cat: Catalog, todo: list[str], siblings: dict[str, list[str]], library: Path, *, log: Log) -> list[str]:
    """Every campaign of `todo` one round; returns those not finished.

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
    return [n for n in todo if n not in finished]


def _siblings(units: list[Unit]) -> dict[str, list[str]]:
    """Each campaign's campaigns of the same seed (the ones whose models it may reuse)."""
    return {u.campaign: [v.campaign for v in units if v.seed == u.seed and v.campaign != u.campaign] for u in units}


def run_experiment(config: ExperimentConfig, *, log: Log = lambda _: None, jobs: int = 1,
                   report: bool = True) -> ExperimentResult | None:
    """Import, create, drive every campaign to its last budget, and write the comparison report.

    `jobs` > 1 drives the campaigns in that many worker processes (the campaigns dealt out
    among them, one torch thread each), which share nothing but the catalog; the rounds are
    the same as with one process.  `report=False` (the workers) writes no comparison report.
    """
    _check(config)
    if jobs < 1:
        raise UmatError(f"--jobs {jobs}: expected 1 or more worker processes")
    library = Path(config.library)
    _manifest(library)
    cat = init_catalog(config.db or f"experiment-{config.experiment}.db")
    try:
        import_library(cat, library, log=log)
        units = _campaigns(cat, config, config.steps or DEFAULT_STEPS, log=log)
        siblings = _siblings(units)
        todo = [u.campaign for u in config.driven() if not _finished(cat, u.campaign)]
        if jobs > 1 and len(todo) > 1:
            _workers(config, cat.url, [u for u in config.driven() if u.campaign in todo], jobs, log=log)
            todo = []
        while todo:  # in turns: every campaign one round, then the next round of each
            todo = _turn(cat, todo, siblings, library, log=log)
            if report:
                write_report(cat, config.experiment, units)  # partial results after every turn
        if not report:
            return None
        html, data = write_report(cat, config.experiment, units)
        return ExperimentResult(html=html, json=html.with_suffix(".json"), url=shown(cat.url),
                                finished=all(_finished(cat, u.campaign) for u in units),
                                beats_random=data["beats_random"])
    finally:
        cat.close()


def deal(units: list[Unit], jobs: int) -> list[list[Unit]]:
    """`units` in at most `jobs` contiguous groups of nearly equal size.

    Contiguous in the seed-by-seed order: the strategies of one seed mostly land in one
    worker, which trains their shared rounds once and reuses the model for the others.
    """
    n = min(jobs, len(units))
    size, extra = divmod(len(units), n)
    groups, start = [], 0
    for i in range(n):
        end = start + size + (1 if i < extra else 0)
        groups.append(units[start:end])
        start = end
    return groups


def _label(unit: Unit, config: ExperimentConfig) -> str:
    """A campaign as the worker lines name it: its strategy, and its seed when there are several."""
    return unit.strategy if len(config.seed_list) == 1 else f"{unit.strategy} (seed {unit.seed})"


def _workers(config: ExperimentConfig, url: str, units: list[Unit], jobs: int, *, log: Log) -> None:
    """Drive `units` in `jobs` worker processes (`python -m pipelines.experiment CONFIG`)."""
    groups = deal(units, jobs)
    # cores are shared out by processes, not threads; the URL goes by the environment, not the
    # command line, which every user of the machine can read (`ps`) with its password
    env = {**os.environ, "OMP_NUM_THREADS": "1", WORKER_DB: url}
    procs = []
    for group in groups:
        worker = {**asdict(config), "library": str(config.library), "db": None,
                  "units": [[u.strategy, u.seed] for u in group]}
        log(f"worker {len(procs) + 1} of {len(groups)}: {', '.join(_label(u, config) for u in group)}")
        procs.append((group, subprocess.Popen([sys.executable, "-m", "pipelines.experiment", json.dumps(worker)],
                                              env=env)))
    failed = [(group, proc.wait()) for group, proc in procs]
    failed = [(group, rc) for group, rc in failed if rc != 0]
    if failed:
        raise UmatError("experiment workers failed: "
                        + "; ".join(f"{', '.join(_label(u, config) for u in g)} (exit {rc})" for g, rc in failed)
                        + "; run the same command again to carry on")


def _worker(argv: list[str]) -> int:
    """A worker of `run_experiment(jobs=N)`: drive the given campaigns, write no report."""
    console = Console(stderr=True)
    fields = json.loads(argv[0])
    config = ExperimentConfig(**{**fields, "library": Path(fields["library"]), "db": os.environ[WORKER_DB]})
    try:
        run_experiment(config, log=lambda line: console.print(line, highlight=False, soft_wrap=True), report=False)
    except UmatError as e:
        console.print(f"error: {e}", highlight=False, soft_wrap=True)
        return e.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(_worker(sys.argv[1:]))
