"""The comparison of an experiment's strategies over seeds: experiment_report.html and .json.

`read_runs` gathers every evaluated round of every (strategy, seed) campaign.  Per budget and
strategy, each test metric over seeds (`over_seeds`: mean, sd, min–max) with a 95% bootstrap
interval over the test materials pooled over seeds (`bootstrap_mean`).  Per budget, a
strategy against random (`compare`): the difference seed by seed (one seed, one cold start:
the pairs share it), its mean over seeds, a 95% t-interval over seeds (training noise) and
the paired bootstrap interval over test materials pooled over seeds (test-split noise); the
difference is "clear" when every interval there is excludes 0.  The headline
(`match_shares`): the share of the pool σ_BRDF needs to match random's L_BRDF at each budget,
by linear interpolation on σ_BRDF's mean curve.  Per strategy, where the campaign's stopping
rule would have stopped each seed (`pipelines.stopping.would_stop`, post hoc on the same test
L_BRDF; the experiment's campaigns run every budget) and what that model cost in measurements
beside measuring everything.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import select

from catalog.db import Catalog, shown
from catalog.models import Campaign, Material, Round, Selection
from catalog.names import safe_child
from pipelines import plots
from pipelines.formatting import dump_json, fmt, is_number, render_template
from pipelines.campaigns import is_cold_start
from pipelines.recipe import DEFAULTS, setting
from pipelines.seed_stats import bootstrap_mean, excludes_zero, match_share, over_seeds, paired_differences, t_interval
from pipelines.shared_models import reused
from pipelines.stopping import would_stop
from pipelines.workspace import round_dir, runs_dir
from umat_al.errors import UmatError
from umat_al.io import atomic_bytes

METHOD, BASELINE, DIVERSE = "sigma_brdf", "random", "sigma_brdf_diverse"
#: The metrics a strategy is judged on (pearson_sigma_lbrdf describes the model, not the picks).
JUDGED = ("l_brdf", "angular_deg", "rough_l1", "spec_l1", "rough_rho", "spec_rho")
#: Judged metrics that are means over the test materials: their difference gets a paired bootstrap CI.
PAIRED = ("l_brdf", "angular_deg", "rough_l1", "spec_l1")
#: Per-material values kept from each round (the trivial predictor's where the round has them).
PER_MATERIAL = (*PAIRED, "trivial_l_brdf", "trivial_angular_deg")
ACCURACY = ("l_brdf", "angular_deg", "rough_l1", "spec_l1", "rough_rho", "spec_rho", "artifact_rate")
TRIVIAL = ("skill_l_brdf", "skill_angular_deg", "trivial_l_brdf", "trivial_angular_deg", "trivial_rough_l1",
           "trivial_spec_l1")
UNCERTAINTY = ("pearson_sigma_lbrdf", "spearman_sigma_lbrdf", "ause", "ause_random", "topk_capture")
#: Labels of the metrics beyond plots.METRICS: key -> (label, lower_is_better).
_MORE_LABELS = {
    "skill_l_brdf": ("skill on L_BRDF (1 − L_BRDF / trivial)", False),
    "skill_angular_deg": ("skill on angular error (1 − error / trivial)", False),
    "trivial_l_brdf": ("trivial predictor: L_BRDF", True),
    "trivial_angular_deg": ("trivial predictor: angular error (°)", True),
    "trivial_rough_l1": ("trivial predictor: roughness L1", True),
    "trivial_spec_l1": ("trivial predictor: specular L1", True),
    "spearman_sigma_lbrdf": ("Spearman ρ (σ_BRDF, L_BRDF)", False),
    "ause": ("AUSE: ranking by σ_BRDF against ranking by the error (0 is perfect)", True),
    "ause_random": ("AUSE of a random ranking (reference)", True),
    "topk_capture": ("top-k capture: share of the k worst caught by the k highest σ_BRDF", False),
}
LABELS: dict[str, tuple[str, bool]] = {**_MORE_LABELS, **plots.METRICS}


@dataclass(frozen=True)
class Unit:
    """One campaign of an experiment: a strategy with a seed."""

    strategy: str
    seed: int
    campaign: str


# --- reading the rounds ----------------------------------------------------------------------------

def train_set_id(codes: list[str] | None) -> str | None:
    """A short fingerprint of the codes a round trained on (None where they are not known)."""
    if codes is None:
        return None
    return hashlib.sha256("\n".join(sorted(codes)).encode()).hexdigest()[:16]


def _train_set(cat: Catalog, campaign: str, index: int) -> str | None:
    """The fingerprint of the codes a round trained on (rounds freeze them in data/train.json)."""
    try:
        codes = json.loads((round_dir(cat, campaign, index) / "data" / "train.json").read_text())["codes"]
    except (OSError, ValueError, KeyError):
        return None
    return train_set_id(codes)


def point(campaign: str, index: int, budget: float, metrics: dict[str, Any], timings: dict[str, Any] | None,
          train_set: str | None) -> dict[str, Any]:
    """An evaluated round as the comparison reads it: budget, training set, test metrics, timings."""
    return {"round": index, "budget": budget, "n_train": metrics.get("n_train"), "train_set": train_set,
            "test": dict(metrics.get("test") or {}), "timings": dict(timings or {}),
            "per_material": {row["code"]: {k: row.get(k) for k in PER_MATERIAL}
                             for row in metrics.get("per_material") or []},
            "report": f"../{campaign}/round-{index}/report.html"}


def _point(cat: Catalog, camp: Campaign, r: Round) -> dict[str, Any]:
    """An evaluated round of the catalog as the comparison reads it (`point`)."""
    return point(camp.name, r.index, r.budget, r.metrics, r.timings, _train_set(cat, camp.name, r.index))


def _facts(s, unit: Unit, camp: Campaign, rounds: list[Round], pts: list[dict]) -> dict[str, Any]:
    """A campaign's set-up, where it stands, its cold-start pick and its seconds by kind of work."""
    cold = next((r for r in rounds if is_cold_start(r)), None)
    picks = [] if cold is None else list(s.scalars(
        select(Material.code).join(Selection, Selection.material_id == Material.id)
        .where(Selection.round_id == cold.id).order_by(Material.code)))
    spent = {k: sum(float((r.timings or {}).get(k, 0.0)) for r in rounds)
             for k in ("train_s", "evaluate_s", "score_s", "select_s")}
    return {"strategy": unit.strategy, "seed": unit.seed, "budgets": list(camp.budgets), "preset": camp.preset,
            "steps": camp.steps, "rounds": len(rounds), "state": rounds[-1].state if rounds else "new",
            "last_budget": pts[-1]["budget"] if pts else None, "cold_start": picks,
            "min_improvement": setting(camp, "min_improvement"), **spent}


def read_runs(cat: Catalog, units: list[Unit]) -> tuple[dict[str, dict], dict[str, dict[str, list[dict]]]]:
    """(facts by campaign, evaluated rounds by strategy and seed, in budget order)."""
    facts: dict[str, dict] = {}
    runs: dict[str, dict[str, list[dict]]] = {}
    with cat.session() as s:
        for unit in units:
            camp = s.scalar(select(Campaign).where(Campaign.name == unit.campaign))
            if camp is None:
                raise UmatError(f"{shown(cat.url)}: no campaign {unit.campaign!r} for this experiment")
            rounds = list(s.scalars(select(Round).where(Round.campaign_id == camp.id).order_by(Round.index)))
            pts = [{"seed": unit.seed, "campaign": camp.name, **_point(cat, camp, r)} for r in rounds if r.metrics]
            facts[camp.name] = _facts(s, unit, camp, rounds, pts)
            runs.setdefault(unit.strategy, {})[str(unit.seed)] = pts
    return facts, runs


def _at(runs_of: dict[str, list[dict]], budget: float) -> dict[str, dict]:
    """A strategy's point at `budget`, seed by seed (the seeds that reached it)."""
    return {seed: p for seed, pts in runs_of.items() for p in pts if p["budget"] == budget}


def _budgets(runs: dict[str, dict[str, list[dict]]]) -> list[float]:
    """Every budget any strategy reached with any seed, increasing."""
    return sorted({p["budget"] for by_seed in runs.values() for pts in by_seed.values() for p in pts})


# --- per budget and strategy -------------------------------------------------------------------------

def level(points: dict[str, dict], metric: str) -> dict[str, Any]:
    """One strategy's `metric` at one budget over seeds, with the bootstrap interval over test materials."""
    stats = over_seeds({seed: p["test"].get(metric) for seed, p in points.items()})
    if metric in PER_MATERIAL:
        stats["ci"] = bootstrap_mean([np.array([row.get(metric) if is_number(row.get(metric)) else np.nan
                                                for row in (p.get("per_material") or {}).values()])
                                      for p in points.values()])
    return stats


def table(runs: dict[str, dict[str, list[dict]]], metrics: tuple[str, ...]) -> list[dict[str, Any]]:
    """Per budget: each strategy's metrics over seeds (None for a strategy that has not reached it)."""
    rows = []
    for budget in _budgets(runs):
        values = {}
        for strategy, by_seed in runs.items():
            points = _at(by_seed, budget)
            values[strategy] = {m: level(points, m) for m in metrics} if points else None
        rows.append({"budget": budget, "values": values})
    return rows


def mean_series(runs: dict[str, dict[str, list[dict]]]) -> dict[str, list[dict[str, Any]]]:
    """Each strategy's mean curve over seeds: [{"budget", "n_train", "test": {metric: mean}, "seeds"}]."""
    out = {}
    for strategy, by_seed in runs.items():
        curve = []
        for budget in sorted({p["budget"] for pts in by_seed.values() for p in pts}):
            points = _at(by_seed, budget)
            keys = sorted({k for p in points.values() for k in p["test"]})
            curve.append({"budget": budget, "seeds": len(points),
                          "n_train": over_seeds({s: p.get("n_train") for s, p in points.items()})["mean"],
                          "test": {k: over_seeds({s: p["test"].get(k) for s, p in points.items()})["mean"]
                                   for k in keys}})
        out[strategy] = curve
    return out


# --- against a baseline ----------------------------------------------------------------------------

def _cell(pairs: dict[str, tuple[dict, dict]], metric: str) -> dict[str, Any] | None:
    """`metric` of method vs baseline over the seeds both reached: levels, the difference, its intervals."""
    both = {seed: (a["test"].get(metric), b["test"].get(metric)) for seed, (a, b) in pairs.items()}
    both = {seed: (x, y) for seed, (x, y) in both.items() if is_number(x) and is_number(y)}
    if not both:
        return None
    lower = LABELS[metric][1]
    d = over_seeds({seed: x - y for seed, (x, y) in both.items()})
    cell = {"method": over_seeds({s: x for s, (x, _) in both.items()})["mean"],
            "baseline": over_seeds({s: y for s, (_, y) in both.items()})["mean"],
            "better": bool(d["mean"] < 0 if lower else d["mean"] > 0), "diff": d["mean"], "sd": d["sd"],
            "seed_range": [d["min"], d["max"]], "by_seed": d["by_seed"], "seeds": d["n"],
            "seed_ci": t_interval(d)}
    if metric in PAIRED:
        groups = [paired_differences(pairs[s][0].get("per_material"), pairs[s][1].get("per_material"), metric)
                  for s in both]
        cell["ci"], cell["n"] = bootstrap_mean(groups), sum(len(g) for g in groups)
    intervals = [i for i in (cell.get("ci"), cell["seed_ci"]) if i is not None]
    cell["clear"] = all(excludes_zero(i) for i in intervals) if intervals else None
    return cell


def compare(runs: dict[str, dict[str, list[dict]]], *, method: str = METHOD,
            baseline: str = BASELINE) -> dict[str, Any] | None:
    """At each budget both reached, `method` against `baseline` on each judged metric, over seeds.

    A budget where, seed by seed, both trained on the very same materials (the first: the
    shared cold start; the whole pool) is shown but not judged; `every_budget` (better on the
    mean over seeds) and `every_budget_clear` (better and clear) cover the others.
    """
    if method not in runs or baseline not in runs:
        return None
    rows = []
    for budget in _budgets({k: runs[k] for k in (method, baseline)}):
        a, b = _at(runs[method], budget), _at(runs[baseline], budget)
        pairs = {seed: (a[seed], b[seed]) for seed in sorted(set(a) & set(b), key=int)}
        if not pairs:
            continue
        same = all(x.get("train_set") is not None and x.get("train_set") == y.get("train_set")
                   for x, y in pairs.values())
        cells = {m: c for m in JUDGED if (c := _cell(pairs, m)) is not None}
        rows.append({"budget": budget, "seeds": list(pairs), "same_training_set": same, "cells": cells})
    judged = [r for r in rows if not r["same_training_set"]]
    shown = [m for m in JUDGED if any(m in r["cells"] for r in judged)]
    return {"method": method, "baseline": baseline, "rows": rows,
            "every_budget": {m: all(r["cells"][m]["better"] for r in judged if m in r["cells"]) for m in shown},
            "every_budget_clear": {m: all(r["cells"][m]["better"] and bool(r["cells"][m]["clear"])
                                          for r in judged if m in r["cells"]) for m in shown},
            "budgets": [r["budget"] for r in judged],
            "same_training_set": [r["budget"] for r in rows if r["same_training_set"]]}


def match_shares(series: dict[str, list[dict]], *, method: str = METHOD, baseline: str = BASELINE,
                 metric: str = "l_brdf", pool: int = 0) -> list[dict[str, Any]] | None:
    """Per budget of `baseline`: the share of the pool `method` needs to match its mean `metric`."""
    if method not in series or baseline not in series:
        return None
    lower = LABELS[metric][1]
    curve = [(p["budget"], p["test"].get(metric)) for p in series[method]]
    reached = max((b for b, v in curve if is_number(v)), default=None)
    rows = []
    for p in series[baseline]:
        target = p["test"].get(metric)
        needs = match_share(curve, target, lower=lower) if is_number(target) else None
        rows.append({"budget": p["budget"], "baseline": target, "needs": needs,
                     "materials": math.ceil(needs * pool / 100 - 1e-9) if needs is not None else None,
                     "saving": p["budget"] - needs if needs is not None else None,
                     "method_reached": reached})
    return rows


# --- the report ----------------------------------------------------------------------------------

def _cold_starts(facts: dict[str, dict]) -> dict[str, Any]:
    """Per seed: whether every strategy had the very same cold-start pick."""
    picks: dict[str, set] = {}
    for f in facts.values():
        if f["cold_start"]:
            picks.setdefault(str(f["seed"]), set()).add(tuple(f["cold_start"]))
    return {seed: len(sets) == 1 for seed, sets in picks.items()}


def _cost(facts: dict[str, dict], reuses: list[dict]) -> dict[str, Any]:
    """Seconds of training, evaluation, scoring and selection summed over the campaigns, and by strategy."""
    keys = ("train_s", "evaluate_s", "score_s", "select_s")
    by_strategy: dict[str, dict[str, float]] = {}
    for f in facts.values():
        mine = by_strategy.setdefault(f["strategy"], dict.fromkeys(keys, 0.0))
        for k in keys:
            mine[k] += f[k]
    total = {k: sum(f[k] for f in facts.values()) for k in keys}
    return {**total, "total_s": sum(total.values()), "by_strategy": by_strategy, "models_reused": len(reuses)}


def experiment_data(cat: Catalog, name: str, units: list[Unit]) -> dict[str, Any]:
    """Everything the comparison report shows (the JSON written beside the HTML), read from the catalog."""
    facts, runs = read_runs(cat, units)
    with cat.session() as s:
        n_pool = len(list(s.scalars(select(Material.id).where(Material.split == "pool"))))
        n_test = len(list(s.scalars(select(Material.id).where(Material.split == "test"))))
    return assemble(name, shown(cat.url), facts, runs, pool=n_pool, test=n_test,
                    seeds=sorted({u.seed for u in units}), shared=reused(cat, list(facts)))


def assemble(name: str, url: str, facts: dict[str, dict], runs: dict[str, dict[str, list[dict]]], *,
             pool: int, test: int, seeds: list[int], shared: list[dict]) -> dict[str, Any]:
    """The comparison of `runs` (strategy -> seed -> evaluated rounds), as `experiment_data` returns it."""
    series = mean_series(runs)
    versus = {st: compare(runs, method=st) for st in runs if st != BASELINE}
    colds = _cold_starts(facts)
    match = {st: match_shares(series, method=st, pool=pool) for st in runs if st != BASELINE}
    data = {"experiment": name, "catalog": url, "pool": pool, "test": test, "seeds": seeds,
            "strategies": list(runs), "campaigns": facts, "runs": runs, "series": series,
            "table": table(runs, ACCURACY + TRIVIAL + UNCERTAINTY),
            "vs_random": {st: v for st, v in versus.items() if v is not None},
            "beats_random": versus.get(METHOD), "diverse_vs_topk": compare(runs, method=DIVERSE, baseline=METHOD),
            "match_random": match, "headline": headline(match.get(METHOD), len(seeds)),
            "cold_start": colds, "same_cold_start": all(colds.values()) if colds else None,
            "shared_models": shared, "cost": _cost(facts, shared),
            "stopping": would_stop(runs, facts, pool=pool, default=DEFAULTS["min_improvement"]),
            "finished": bool(facts) and all(f["state"] == "done" and f["last_budget"] == max(f["budgets"])
                                            for f in facts.values())}
    data["summary"] = _summary(data)
    return data


def headline(rows: list[dict] | None, n_seeds: int) -> str:
    """The match share in one sentence: how much of the pool σ_BRDF needs for random's L_BRDF."""
    if not rows:
        return "How much of the pool σ_BRDF needs to match random: not known yet (both need evaluated rounds)."
    parts = [f"{fmt(r['needs'], 3)}% for random's {fmt(r['budget'])}%" if r["needs"] is not None
             else f"not reached for random's {fmt(r['budget'])}% (σ_BRDF's curve ends at {fmt(r['method_reached'])}%)"
             for r in rows]
    seeds = f"mean over {n_seeds} seeds" if n_seeds > 1 else "one seed"
    return f"Share of the pool σ_BRDF needs to match random's L_BRDF ({seeds}): " + "; ".join(parts) + "."


def _summary(d: dict) -> str:
    """The report's opening paragraph: what ran, σ_BRDF against random, the headline, the skill."""
    done = "finished" if d["finished"] else "in progress (partial results)"
    head = (f"Experiment {d['experiment']}: {len(d['strategies'])} strategies × {len(d['seeds'])} seed(s) on "
            f"{d['pool']} pool materials, judged on {d['test']} test materials; {done}. ")
    tail = (" " + d["headline"] if d["match_random"].get(METHOD) else "") + _skill(d["series"].get(METHOD) or [])
    return head + _verdict(d["beats_random"]) + tail


def _verdict(b: dict | None) -> str:
    """σ_BRDF against random in a sentence: at how many judged budgets it has the lower L_BRDF."""
    if b is None or not b["rows"]:
        return "σ_BRDF against random: not comparable (both strategies need an evaluated round)."
    same = (f"; not judged at {', '.join(fmt(x) + '%' for x in b['same_training_set'])}, where both trained on "
            f"the very same materials (the shared cold start, or the whole pool)") if b["same_training_set"] else ""
    if not b["budgets"]:
        return "σ_BRDF against random: no budget yet where their training sets differ" + same + "."
    judged = [r for r in b["rows"] if not r["same_training_set"] and "l_brdf" in r["cells"]]
    wins = sum(r["cells"]["l_brdf"]["better"] for r in judged)
    clear = sum(r["cells"]["l_brdf"]["better"] and bool(r["cells"]["l_brdf"]["clear"]) for r in judged)
    every = [m for m, ok in b["every_budget"].items() if ok]
    return (f"σ_BRDF has a lower mean L_BRDF than random at {wins} of {len(b['budgets'])} judged budgets"
            f" ({', '.join(fmt(x) + '%' for x in b['budgets'])}), clearly (clear of seed and test-split noise) "
            f"at {clear}; it beats random at every judged budget on "
            + (", ".join(LABELS[m][0] for m in every) if every else "no metric") + same + ".")


def _skill(curve: list[dict]) -> str:
    """σ_BRDF's skill over the trivial predictor at its last budget, where the rounds measured it."""
    last = next((p for p in reversed(curve) if is_number(p["test"].get("skill_l_brdf"))), None)
    if last is None:
        return ""
    angular = last["test"].get("skill_angular_deg")
    return (f" Against the trivial predictor, σ_BRDF's skill at {fmt(last['budget'])}% is "
            f"{fmt(last['test']['skill_l_brdf'], 3)} on L_BRDF"
            + (f" and {fmt(angular, 3)} on the angular error" if is_number(angular) else "")
            + " (1 − metric / trivial; above 0 beats it).")


def render_html(data: dict[str, Any], figure: str | None) -> str:
    """experiment_report.html of `assemble`'s data (`figure`: the curves' data URI, or None)."""
    return render_template("experiment_report.html", d=data, figure=figure, labels=LABELS, judged=JUDGED,
                  groups={"accuracy": ACCURACY, "trivial": TRIVIAL, "uncertainty": UNCERTAINTY})


def write_report(cat: Catalog, name: str, units: list[Unit]) -> tuple[Path, dict[str, Any]]:
    """experiment_report.html + .json in runs_dir(cat)/experiment-<name>/: (the HTML's path, the data)."""
    data = experiment_data(cat, name, units)
    folder = safe_child(runs_dir(cat), f"experiment-{name}")
    figure = plots.budget_curves(data["series"], metrics=tuple(plots.METRICS),
                                 highlight=METHOD if METHOD in data["series"] else None) \
        if any(data["series"].values()) else None
    folder.mkdir(parents=True, exist_ok=True)
    atomic_bytes(folder / "experiment_report.json", dump_json(data), fsync=True)
    atomic_bytes(folder / "experiment_report.html", render_html(data, figure).encode(), fsync=True)
    return folder / "experiment_report.html", data
