"""The docs' tables, rendered from an experiment's records: `umat-al experiment-table experiments/NAME`.

The records (`pipelines.experiment_records`) are read into the shapes the comparison report
uses (`pipelines.comparison.assemble`: per budget and strategy the mean over seeds, against
random the differences with their intervals, the share of the pool that matches random), and
printed as markdown: nothing in a doc's table is typed by hand.  Only complete round records
count; a campaign's rounds after an incomplete one are left out until they are recorded again.
"""

from __future__ import annotations

from typing import Any

from pipelines.comparison import BASELINE, LABELS, assemble, point, train_set_id
from pipelines.experiment_records import BadRecords, Records, RoundRecord
from pipelines.formatting import fmt
from pipelines.recipe import DEFAULTS

#: The metrics the tables show unless asked for others.
SHOWN = ("l_brdf", "angular_deg")
COSTS = ("train_s", "evaluate_s", "score_s", "select_s")


def _complete(records: Records, name: str) -> list[RoundRecord]:
    out = []
    for rec in records.rounds(name):
        if not isinstance(rec, RoundRecord):
            break
        out.append(rec)
    return out


def _timings(rec: RoundRecord) -> dict[str, Any]:
    return dict((rec.picks or rec.done or {}).get("timings") or rec.data.get("timings") or {})


def _facts(name: str, entry: dict[str, Any], recs: list[RoundRecord], pts: list[dict]) -> dict[str, Any]:
    """What the comparison knows of a campaign (`comparison._facts`), from its records."""
    cold = next((r for r in recs if r.data.get("metrics") is None and r.index == 0), None)
    last = recs[-1] if recs else None
    state = "done" if last is not None and last.done is not None else ("awaiting_labels" if last and last.picks
                                                                        else "recorded")
    return {"strategy": entry["strategy"], "seed": entry["seed"], "budgets": entry["budgets"],
            "preset": entry["preset"], "steps": entry["steps"], "rounds": len(recs), "state": state,
            "last_budget": pts[-1]["budget"] if pts else None,
            "cold_start": sorted(cold.picked) if cold is not None else [],
            "min_improvement": (entry.get("settings") or {}).get("min_improvement", DEFAULTS["min_improvement"]),
            **{k: sum(float(_timings(r).get(k, 0.0)) for r in recs) for k in COSTS}}


def read(records: Records) -> dict[str, Any]:
    """The comparison's data (`comparison.assemble`) of every complete round in the records."""
    exp = records.experiment()
    if exp is None:
        raise BadRecords(f"{records.experiment_file}: no such file; give an experiment's records folder "
                         f"(experiments/NAME, written by `umat-al experiment`)")
    facts: dict[str, dict] = {}
    runs: dict[str, dict[str, list[dict]]] = {}
    for name, entry in sorted(exp.get("campaigns", {}).items(), key=lambda kv: (kv[1]["seed"], kv[0])):
        recs = _complete(records, name)
        pts = [{"seed": entry["seed"], "campaign": name,
                **point(name, r.index, r.data["budget"], r.data["metrics"], _timings(r),
                        train_set_id(r.data.get("train_codes")))} for r in recs if r.data.get("metrics")]
        facts[name] = _facts(name, entry, recs, pts)
        runs.setdefault(entry["strategy"], {})[str(entry["seed"])] = pts
    library = exp.get("library") or {}
    test = len(library.get("test_split") or [])
    return assemble(exp["experiment"], str(records.root), facts, runs, pool=int(library.get("pool") or 0),
                    test=test, seeds=list(exp.get("seeds") or []), shared=[])


def _stat(cell: dict[str, Any] | None) -> str:
    if not cell or cell.get("mean") is None:
        return "—"
    sd = f" ± {fmt(cell['sd'])}" if cell.get("sd") is not None else ""
    return f"{fmt(cell['mean'])}{sd} ({cell['n']})"


def _interval(ci: list[float] | None) -> str:
    return f"[{fmt(ci[0])}, {fmt(ci[1])}]" if ci else "—"


def levels(data: dict[str, Any], metrics: tuple[str, ...]) -> list[str]:
    """Per budget and strategy: each metric's mean ± sd over seeds (seeds reached)."""
    head = ["budget %", "strategy", *(LABELS[m][0] for m in metrics)]
    lines = [_row(head), _row(["---"] * len(head))]
    for row in data["table"]:
        for strategy, values in row["values"].items():
            if values is not None:
                lines.append(_row([fmt(row["budget"]), f"`{strategy}`", *(_stat(values.get(m)) for m in metrics)]))
    return lines


def versus(data: dict[str, Any], metrics: tuple[str, ...]) -> list[str]:
    """Per strategy and budget against random: the mean paired difference, its t-interval over seeds,
    its bootstrap interval over test materials, and whether both exclude 0."""
    head = ["strategy", "budget %", "metric", "difference (mean over seeds)", "t-interval over seeds",
            "bootstrap over test materials", "clear"]
    lines = [_row(head), _row(["---"] * len(head))]
    for strategy, vs in data["vs_random"].items():
        for row in vs["rows"]:
            for m in metrics:
                cell = row["cells"].get(m)
                if cell is None:
                    continue
                clear = "same training set" if row["same_training_set"] else \
                    {True: "yes", False: "no", None: "—"}[cell.get("clear")]
                lines.append(_row([f"`{strategy}`", fmt(row["budget"]), LABELS[m][0], fmt(cell["diff"]),
                                   _interval(cell.get("seed_ci")), _interval(cell.get("ci")), clear]))
    return lines


def shares(data: dict[str, Any]) -> list[str]:
    """Per strategy: the share of the pool it needs to match random's mean L_BRDF at each budget."""
    lines = [_row(["strategy", f"`{BASELINE}` at budget %", f"`{BASELINE}`'s L_BRDF", "share it needs %",
                   "materials"]), _row(["---"] * 5)]
    for strategy, rows in data["match_random"].items():
        for r in rows or []:
            needs = fmt(r["needs"], 3) if r["needs"] is not None else f"not reached (up to {fmt(r['method_reached'])})"
            lines.append(_row([f"`{strategy}`", fmt(r["budget"]), fmt(r["baseline"]), needs, fmt(r["materials"])]))
    return lines


def by_seed(data: dict[str, Any], metrics: tuple[str, ...]) -> list[str]:
    """Every evaluated round: strategy, seed, budget, materials trained on and each metric."""
    head = ["strategy", "seed", "budget %", "measured", *(LABELS[m][0] for m in metrics)]
    lines = [_row(head), _row(["---"] * len(head))]
    for strategy, seeds in data["runs"].items():
        for seed, pts in seeds.items():
            lines += [_row([f"`{strategy}`", seed, fmt(p["budget"]), fmt(p["n_train"]),
                            *(fmt(p["test"].get(m)) for m in metrics)]) for p in pts]
    return lines


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def render(records: Records, metrics: tuple[str, ...] = SHOWN, *, seeds: bool = False) -> str:
    """The markdown tables of an experiment's records (levels, against random, match shares)."""
    data = read(records)
    unknown = [m for m in metrics if m not in LABELS]
    if unknown:
        raise BadRecords(f"--metrics {','.join(metrics)}: {unknown[0]} is not a metric; known: {', '.join(LABELS)}")
    parts = [f"Experiment `{data['experiment']}` ({data['pool']} pool and {data['test']} test materials, seeds "
             f"{', '.join(str(s) for s in data['seeds'])}; {'finished' if data['finished'] else 'not finished'}), "
             f"from `{records.root.as_posix()}`.", "", *levels(data, metrics)]
    if data["vs_random"]:
        parts += ["", *versus(data, metrics)]
    if any(data["match_random"].values()):
        parts += ["", *shares(data)]
    if seeds:
        parts += ["", *by_seed(data, metrics)]
    return "\n".join(parts) + "\n"
