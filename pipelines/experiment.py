"""The paper's active-learning experiment (§6.5): one campaign per strategy, one comparison.

`run_experiment` imports a library (every scan, and the measurements of the test split only),
creates one campaign per strategy with the same budgets, preset, steps and seed, and drives
them round by round with the simulated gonioreflectometer (`pipelines.simulate_lab`), taking
the campaigns in turn so that, if it is stopped, every strategy has reached about the same
budget.  All campaigns share one catalog with `labels="campaign"`: a campaign trains only on
the materials it requested itself (see `pipelines.campaigns`), so a measurement revealed for
one strategy never leaks into another's training set, and every cold start is the same
seeded, family-stratified pick.  Run again, it carries on where it stopped (finished rounds
are not redone) and rewrites the comparison report:
`runs_dir(cat)/experiment-<name>/experiment_report.html` and `.json`.
"""

from __future__ import annotations

import csv
import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select

from catalog.db import Catalog, init_catalog
from catalog.models import Campaign, Material, Measurement, Round, Selection
from pipelines import plots
from pipelines.campaigns import DEFAULT_STEPS, check_budgets, create_campaign
from pipelines.importing import import_measurements, import_scans
from pipelines.report import dump_json, fmt, render, write_atomic
from pipelines.rounds import COLD_START, run as run_rounds
from pipelines.simulate_lab import simulate_lab
from pipelines.workspace import round_dir, runs_dir
from umat_al.errors import BadManifest, UmatError
from umat_al.strategies import get_strategy

Log = Callable[[str], None]
METHOD, BASELINE = "sigma_brdf", "random"
#: The metrics a strategy is judged on (pearson_sigma_lbrdf describes the model, not the picks).
JUDGED = ("l_brdf", "angular_deg", "rough_l1", "spec_l1", "rough_rho", "spec_rho")
#: Judged metrics that are means over the test materials: their difference gets a paired bootstrap CI.
PAIRED = ("l_brdf", "angular_deg", "rough_l1", "spec_l1")
BOOTSTRAP = 2000


class ExperimentMismatch(UmatError):
    """An experiment of that name exists with other settings (or the catalog holds other materials)."""


@dataclass
class ExperimentConfig:
    library: Path
    strategies: list[str] = field(default_factory=lambda: [METHOD, BASELINE, "sigma_normals", "sigma_rough",
                                                           "sigma_spec"])
    budgets: list[float] = field(default_factory=lambda: [10.0, 20.0, 40.0, 60.0, 80.0, 100.0])
    preset: str = "small"
    steps: int | None = None
    seed: int = 0
    name: str | None = None
    db: str | None = None          # default: ./experiment-<name>.db
    settings: dict[str, Any] = field(default_factory=dict)  # Campaign.settings (samples, train.batch, …)

    @property
    def experiment(self) -> str:
        return self.name or Path(self.library).resolve().name

    def campaign(self, strategy: str) -> str:
        return f"{self.experiment}-{strategy}"


@dataclass
class ExperimentResult:
    html: Path
    json: Path
    url: str
    finished: bool
    beats_random: dict[str, Any] | None


def _manifest(library: Path) -> Path:
    manifest = library / "manifest.csv" if library.is_dir() else library
    if not manifest.is_file():
        raise BadManifest(f"{manifest}: no such manifest; --library is a folder with manifest.csv "
                          f"(make one with `umat-al synth --out DIR`)")
    return manifest


def _check(config: ExperimentConfig) -> None:
    if not config.strategies:
        raise UmatError("give at least one strategy (--strategies sigma_brdf,random)")
    if len(set(config.strategies)) != len(config.strategies):
        raise UmatError(f"--strategies {','.join(config.strategies)}: a strategy is named twice")
    for name in config.strategies:
        get_strategy(name)  # UnknownStrategy lists the known ones
    check_budgets(config.budgets)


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
        raise ExperimentMismatch(f"{cat.url}: the catalog holds {len(strangers)} material(s) that are not in "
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


def _campaigns(cat: Catalog, config: ExperimentConfig, steps: int, *, log: Log) -> list[str]:
    """One campaign per strategy, created or (when re-run) checked to be the same experiment."""
    names = []
    want = {"budgets": [float(b) for b in config.budgets], "preset": config.preset, "steps": steps,
            "seed": config.seed, "settings": {"labels": "campaign", **config.settings}}
    for strategy in config.strategies:
        name = config.campaign(strategy)
        with cat.session() as s:
            camp = s.scalar(select(Campaign).where(Campaign.name == name))
            have = None if camp is None else {"budgets": [float(b) for b in camp.budgets], "preset": camp.preset,
                                              "steps": camp.steps, "seed": camp.seed,
                                              "settings": dict(camp.settings or {})}
        if camp is None:
            create_campaign(cat, name, strategy=strategy, budgets=config.budgets, preset=config.preset,
                            steps=steps, seed=config.seed, labels="campaign", settings=config.settings,
                            actor="experiment")
            log(f"campaign {name}: created ({strategy})")
        elif have != want or camp.strategy != strategy:
            differ = ", ".join(f"{k} {have[k]} (asked: {want[k]})" for k in want if have[k] != want[k])
            raise ExperimentMismatch(f"campaign {name} exists with other settings: {differ or camp.strategy}; "
                                     f"re-run with the same settings to carry on, or pick another --name or --db")
        names.append(name)
    return names


def _finished(cat: Catalog, name: str) -> bool:
    with cat.session() as s:
        camp = s.scalar(select(Campaign).where(Campaign.name == name))
        last = s.scalar(select(Round).where(Round.campaign_id == camp.id).order_by(Round.index.desc()).limit(1))
        return bool(last and last.state == "done" and last.strategy != COLD_START
                    and last.budget >= max(camp.budgets))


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


def run_experiment(config: ExperimentConfig, *, log: Log = lambda _: None, jobs: int = 1,
                   report: bool = True) -> ExperimentResult | None:
    """Import, create, drive every campaign to its last budget, and write the comparison report.

    `jobs` > 1 drives the campaigns in that many worker processes (the strategies dealt out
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
        names = _campaigns(cat, config, config.steps or DEFAULT_STEPS, log=log)
        todo = [n for n in names if not _finished(cat, n)]
        if jobs > 1 and len(todo) > 1:
            _workers(config, cat.url, [s for s, n in zip(config.strategies, names) if n in todo], jobs, log=log)
            todo = []
        while todo:  # in turns: every strategy one round, then the next round of each
            todo = [n for n in todo if not _advance(cat, n, library, log=log)]
            if report:
                _write_report(cat, config.experiment, names)  # partial results after every turn
        if not report:
            return None
        html, data = _write_report(cat, config.experiment, names)
        return ExperimentResult(html=html, json=html.with_suffix(".json"), url=cat.url,
                                finished=all(_finished(cat, n) for n in names), beats_random=data["beats_random"])
    finally:
        cat.close()


def _workers(config: ExperimentConfig, url: str, strategies: list[str], jobs: int, *, log: Log) -> None:
    """Drive `strategies` in `jobs` worker processes (`python -m pipelines.experiment CONFIG`)."""
    groups = [g for g in (strategies[i::jobs] for i in range(jobs)) if g]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}  # cores are shared out by processes, not threads
    procs = []
    for group in groups:
        worker = {**asdict(config), "library": str(config.library), "db": url, "strategies": group}
        log(f"worker {len(procs) + 1} of {len(groups)}: {', '.join(group)}")
        procs.append((group, subprocess.Popen([sys.executable, "-m", "pipelines.experiment", json.dumps(worker)],
                                              env=env)))
    failed = [(group, proc.wait()) for group, proc in procs]
    failed = [(group, rc) for group, rc in failed if rc != 0]
    if failed:
        raise UmatError("experiment workers failed: " + "; ".join(f"{', '.join(g)} (exit {rc})" for g, rc in failed)
                        + "; run the same command again to carry on")


# --- the comparison ----------------------------------------------------------------------------

def _series(cat: Catalog, names: list[str]) -> tuple[dict[str, dict], dict[str, list[dict]]]:
    """(campaign facts by strategy, evaluated rounds by strategy in budget order)."""
    facts, series = {}, {}
    with cat.session() as s:
        for name in names:
            camp = s.scalar(select(Campaign).where(Campaign.name == name))
            if camp is None:
                raise UmatError(f"{cat.url}: no campaign {name!r} for this experiment")
            rounds = list(s.scalars(select(Round).where(Round.campaign_id == camp.id).order_by(Round.index)))
            cold = next((r for r in rounds if r.strategy == COLD_START), None)
            cold_picks = [] if cold is None else list(s.scalars(
                select(Material.code).join(Selection, Selection.material_id == Material.id)
                .where(Selection.round_id == cold.id).order_by(Material.code)))
            pts = [{"round": r.index, "budget": r.budget, "n_train": r.metrics.get("n_train"),
                    "train_set": _train_set(cat, camp.name, r.index),
                    "test": dict(r.metrics.get("test") or {}), "timings": dict(r.timings or {}),
                    "per_material": {row["code"]: {k: row.get(k) for k in PAIRED}
                                     for row in r.metrics.get("per_material") or []},
                    "report": f"../{camp.name}/round-{r.index}/report.html"}
                   for r in rounds if r.metrics]
            facts[camp.strategy] = {"campaign": camp.name, "budgets": list(camp.budgets), "preset": camp.preset,
                                    "steps": camp.steps, "seed": camp.seed, "rounds": len(rounds),
                                    "state": rounds[-1].state if rounds else "new",
                                    "last_budget": pts[-1]["budget"] if pts else None,
                                    "cold_start": cold_picks,
                                    "train_s": sum(p["timings"].get("train_s", 0.0) for p in pts),
                                    "score_s": sum(p["timings"].get("score_s", 0.0) for p in pts)}
            series[camp.strategy] = pts
    return facts, series


def _train_set(cat: Catalog, campaign: str, index: int) -> str | None:
    """A short fingerprint of the codes a round trained on (rounds freeze them in data/train.json)."""
    try:
        codes = json.loads((round_dir(cat, campaign, index) / "data" / "train.json").read_text())["codes"]
    except (OSError, ValueError, KeyError):
        return None
    return hashlib.sha256("\n".join(sorted(codes)).encode()).hexdigest()[:16]


def paired_ci(mine: dict | None, theirs: dict | None, metric: str) -> dict[str, Any]:
    """The 95% bootstrap interval of the mean per-material difference (mine − theirs) of `metric`
    over the test materials both were evaluated on, resampling materials (seeded), and whether
    it excludes 0 ("clear"): is the difference larger than which test materials happen to be
    in the split would make it?  {} where there are no per-material values."""
    codes = sorted(set(mine or {}) & set(theirs or {}))
    d = np.array([mine[c][metric] - theirs[c][metric] for c in codes
                  if mine[c].get(metric) is not None and theirs[c].get(metric) is not None], dtype=np.float64)
    d = d[np.isfinite(d)]
    if len(d) < 2:
        return {}
    rng = np.random.default_rng(0)
    means = d[rng.integers(0, len(d), (BOOTSTRAP, len(d)))].mean(axis=1)
    lo, hi = (float(v) for v in np.percentile(means, [2.5, 97.5]))
    return {"diff": float(d.mean()), "ci": [lo, hi], "clear": bool(lo > 0 or hi < 0), "n": len(d)}


def beats(series: dict[str, list[dict]], *, method: str = METHOD, baseline: str = BASELINE) -> dict[str, Any] | None:
    """At each budget both reached, whether `method` is better than `baseline` on each judged metric.

    A budget where both trained on the very same materials (the first: the shared cold start)
    is shown but not judged; `every_budget` and `budgets` cover the others.  Cells of the
    PAIRED metrics carry `paired_ci`: whether the difference is clear of test-split noise.
    """
    if method not in series or baseline not in series:
        return None
    a = {p["budget"]: p for p in series[method]}
    b = {p["budget"]: p for p in series[baseline]}
    rows = []
    for budget in sorted(set(a) & set(b)):
        same = a[budget].get("train_set") is not None and a[budget].get("train_set") == b[budget].get("train_set")
        cells = {}
        for m in JUDGED:
            x, y = a[budget]["test"].get(m), b[budget]["test"].get(m)
            if x is None or y is None:
                continue
            lower = plots.METRICS[m][1]
            cells[m] = {"method": x, "baseline": y, "better": (x < y) if lower else (x > y),
                        **paired_ci(a[budget].get("per_material"), b[budget].get("per_material"), m)}
        rows.append({"budget": budget, "same_training_set": same, "cells": cells})
    judged = [r for r in rows if not r["same_training_set"]]
    every = {m: all(r["cells"][m]["better"] for r in judged if m in r["cells"])
             for m in JUDGED if any(m in r["cells"] for r in judged)}
    return {"method": method, "baseline": baseline, "rows": rows, "every_budget": every,
            "budgets": [r["budget"] for r in judged],
            "same_training_set": [r["budget"] for r in rows if r["same_training_set"]]}


def experiment_data(cat: Catalog, name: str, campaigns: list[str]) -> dict[str, Any]:
    facts, series = _series(cat, campaigns)
    with cat.session() as s:
        n_pool = len(list(s.scalars(select(Material.id).where(Material.split == "pool"))))
        n_test = len(list(s.scalars(select(Material.id).where(Material.split == "test"))))
    colds = [tuple(f["cold_start"]) for f in facts.values() if f["cold_start"]]
    budgets = sorted({p["budget"] for pts in series.values() for p in pts})
    table = [{"budget": b, "values": {st: next((p["test"] for p in pts if p["budget"] == b), None)
                                      for st, pts in series.items()}} for b in budgets]
    result = beats(series)
    data = {"experiment": name, "catalog": cat.url, "pool": n_pool, "test": n_test, "strategies": facts,
            "series": series, "table": table, "beats_random": result,
            "diverse_vs_topk": beats(series, method="sigma_brdf_diverse", baseline=METHOD),
            "same_cold_start": len(set(colds)) <= 1 if colds else None,
            "finished": all(f["state"] == "done" and f["last_budget"] == max(f["budgets"]) for f in facts.values())}
    data["summary"] = _summary(data)
    return data


def _summary(d: dict) -> str:
    done = "finished" if d["finished"] else "in progress (partial results)"
    head = (f"Experiment {d['experiment']}: {len(d['strategies'])} strategies on {d['pool']} pool materials, "
            f"judged on {d['test']} test materials; {done}.")
    b = d["beats_random"]
    if b is None or not b["rows"]:
        return head + " σ_BRDF against random: not comparable (both strategies need an evaluated round)."
    wins = sum(r["cells"]["l_brdf"]["better"] for r in b["rows"] if "l_brdf" in r["cells"] and not r["same_training_set"])
    same = (f"; not judged at {', '.join(fmt(x) + '%' for x in b['same_training_set'])}, where both trained on "
            f"the very same materials (the shared cold start, or the whole pool)") if b["same_training_set"] else ""
    if not b["budgets"]:
        return head + " σ_BRDF against random: no budget yet where their training sets differ" + same + "."
    every = [m for m, ok in b["every_budget"].items() if ok]
    return (head + f" σ_BRDF has a lower L_BRDF than random at {wins} of {len(b['budgets'])} judged budgets"
            f" ({', '.join(fmt(x) + '%' for x in b['budgets'])}) and beats it at every judged budget on "
            + (", ".join(plots.METRICS[m][0] for m in every) if every else "no metric") + same + ".")


def write_experiment_report(cat: Catalog, name: str, campaigns: list[str]) -> Path:
    """experiment_report.html + .json in runs_dir(cat)/experiment-<name>/; returns the HTML's path."""
    return _write_report(cat, name, campaigns)[0]


def _write_report(cat: Catalog, name: str, campaigns: list[str]) -> tuple[Path, dict[str, Any]]:
    data = experiment_data(cat, name, campaigns)
    folder = runs_dir(cat) / f"experiment-{name}"
    figure = plots.budget_curves(data["series"], highlight=METHOD if METHOD in data["series"] else None) \
        if any(data["series"].values()) else None
    html = render("experiment_report.html", d=data, figure=figure, metric_labels=plots.METRICS, judged=JUDGED)
    write_atomic(folder / "experiment_report.json", dump_json(data))
    write_atomic(folder / "experiment_report.html", html.encode())
    return folder / "experiment_report.html", data


def _worker(argv: list[str]) -> int:
    """A worker of `run_experiment(jobs=N)`: drive the given strategies, write no report."""
    from rich.console import Console

    console = Console(stderr=True)
    fields = json.loads(argv[0])
    config = ExperimentConfig(**{**fields, "library": Path(fields["library"])})
    try:
        run_experiment(config, log=lambda line: console.print(line, highlight=False, soft_wrap=True), report=False)
    except UmatError as e:
        console.print(f"error: {e}", highlight=False, soft_wrap=True)
        return e.exit_code
    return 0


if __name__ == "__main__":
    sys.exit(_worker(sys.argv[1:]))
