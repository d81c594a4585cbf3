"""Recording an experiment as it goes: every round of a campaign that has settled, into its records.

`sync` walks a campaign's rounds in the catalog, in order, and records each one that has come
far enough (`pipelines.experiment_records` for the files):

- a trained round once it is evaluated (its metrics and model committed): round.json (the
  campaign's settings, the commit and code fingerprint, the library's synth settings and hash,
  the codes it trained on, its metrics and timings, its checkpoint's metadata) and its weights;
  the cold start (no model) once it has picked;
- picks.json once the round has picked (the codes in rank order, with the stopping rule's
  verdict and the timings); done.json once it is done without picking (final, or stopped).

A round already recorded is compared with the catalog instead: the codes it trained on, its
test metrics and its picks must be the same, or the records and the catalog tell two stories
(RecordsDisagree, before anything more is done).  Metrics are recorded as the evaluation left
them: the stopping rule's verdict goes with the picks, and the embedding map's "picked" marks,
which picking adds, are put back from the picks when a round is rebuilt.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sqlalchemy import select

from catalog.models import Campaign, Checkpoint, Material, Round, Selection
from pipelines.campaigns import is_cold_start
from pipelines.experiment_records import DONE, MODEL, PICKS, WEIGHTS_MAX, Incomplete, Records, RoundRecord
from pipelines.workspace import round_dir, run_folder
from umat_al.checkpoint import CHECKPOINTS, GENERATOR_FILE, META_FILE
from umat_al.errors import UmatError

SETTLED = ("awaiting_labels", "done")
#: Round.metrics keys that are not the evaluation's: added when the round picks.
NOT_EVALUATION = ("stop",)


class RecordsDisagree(UmatError):
    """An experiment's records and its catalog say different things about the same round."""


@dataclass(frozen=True)
class Provenance:
    """What every record of a run carries: the experiment, the code, the library."""

    experiment: str
    commit: str
    code: dict[str, str]
    library: dict[str, Any]  # {"synth": settings or None, "sha256": …}


def campaign_entry(camp: Campaign) -> dict[str, Any]:
    """A campaign's settings as the records keep them (what a rebuilt campaign is created with)."""
    return {"strategy": camp.strategy, "seed": camp.seed, "budgets": [float(b) for b in camp.budgets],
            "preset": camp.preset, "steps": camp.steps, "warm_start": bool(camp.warm_start),
            "settings": dict(camp.settings or {})}


def evaluation_metrics(metrics: dict[str, Any]) -> dict[str, Any]:
    """Round.metrics as its evaluation wrote them: without what picking adds, without the model's path."""
    out = {k: v for k, v in metrics.items() if k not in NOT_EVALUATION}
    if isinstance(out.get("model"), dict):
        out["model"] = {k: v for k, v in out["model"].items() if k != "checkpoint"}
    if isinstance(out.get("embedding"), dict) and isinstance(out["embedding"].get("points"), list):
        out["embedding"] = {**out["embedding"],
                            "points": [{**p, "picked": False} for p in out["embedding"]["points"]]}
    return out


def _read(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _model(cat, ck: Checkpoint, *, log: Callable[[str], None], who: str) -> tuple[dict[str, Any], Path | None]:
    """(the record's "model" entry, the weights file to copy or None) of a round's checkpoint."""
    run = run_folder(cat, ck.path)
    name = (ck.config or {}).get("checkpoint")
    folder = run / CHECKPOINTS / str(name)
    weights = folder / GENERATOR_FILE
    meta = _read(folder / META_FILE) or {}
    meta = {**meta, "sha256": {GENERATOR_FILE: (meta.get("sha256") or {}).get(GENERATOR_FILE)}}
    size = weights.stat().st_size if weights.is_file() else None
    keep = size is not None and size <= WEIGHTS_MAX
    if not keep:
        why = "missing" if size is None else f"{size} bytes, over the {WEIGHTS_MAX} recorded"
        log(f"{who}: its weights are not recorded ({weights}: {why}); a rebuilt catalog has this round "
            f"without its model")
    config = {k: v for k, v in (ck.config or {}).items() if k != "init_weights"}
    entry = {"file": MODEL if keep else None, "sha256": ck.sha256, "bytes": size, "checkpoint": name,
             "step": ck.step, "preset": ck.preset, "meta": meta, "config": config,
             "history": _read(run / "history.json")}
    return entry, weights if keep else None


def round_data(cat, camp: Campaign, rnd: Round, prov: Provenance, *,
               log: Callable[[str], None]) -> tuple[dict[str, Any], Path | None]:
    """(round.json's data, the weights to record) of a round that is evaluated or, a cold start, has picked."""
    who = f"{camp.name} round {rnd.index}"
    frozen = _read(round_dir(cat, camp.name, rnd.index) / "data" / "train.json")
    data = {"experiment": prov.experiment, "campaign": camp.name, "round": rnd.index, "budget": rnd.budget,
            "strategy": rnd.strategy, "campaign_settings": campaign_entry(camp), "commit": prov.commit,
            "code": prov.code, "library": prov.library, "train_codes": (frozen or {}).get("codes"),
            "metrics": evaluation_metrics(rnd.metrics) if rnd.metrics else None,
            "timings": dict(rnd.timings or {}), "model": None}
    weights = None
    if rnd.checkpoint is not None:
        data["model"], weights = _model(cat, rnd.checkpoint, log=log, who=who)
    return data, weights


def _picks(s, rnd: Round) -> list[dict[str, Any]]:
    return [{"code": code, "rank": sel.rank, "score": sel.score, "reason": sel.reason}
            for sel, code in s.execute(select(Selection, Material.code).join(Material)
                                       .where(Selection.round_id == rnd.id).order_by(Selection.rank))]


def _check_same(rec: RoundRecord, data: dict[str, Any]) -> None:
    """Refuse a catalog round that differs from its record (codes trained on, test metrics)."""
    where = rec.folder / "round.json"
    if rec.data.get("train_codes") != data["train_codes"]:
        raise RecordsDisagree(f"{where}: records round {rec.index} trained on other materials than the catalog's "
                              f"round; the records were made by another catalog: carry on with a new --db "
                              f"(it is rebuilt from the records) or another --records")
    have = ((rec.data.get("metrics") or {}).get("test")) or {}
    want = ((data.get("metrics") or {}).get("test")) or {}
    differ = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
    if differ:
        raise RecordsDisagree(f"{where}: records {differ[0]} {have.get(differ[0])!r} for round {rec.index}, the "
                              f"catalog {want.get(differ[0])!r}; the records were made by another catalog or "
                              f"other code: carry on with a new --db or another --records")


def _check_picks(rec: RoundRecord, picks: list[dict[str, Any]]) -> None:
    if rec.picks is not None and rec.picked != [p["code"] for p in picks]:
        raise RecordsDisagree(f"{rec.folder / PICKS}: round {rec.index} picked {', '.join(rec.picked[:3])}… in the "
                              f"records, {', '.join(p['code'] for p in picks[:3])}… in the catalog; carry on with "
                              f"a new --db (rebuilt from the records) or another --records")


def sync(cat, records: Records, name: str, prov: Provenance, *, log: Callable[[str], None]) -> int:
    """Record every round of campaign `name` that has settled far enough; how many files were added."""
    added = 0
    with cat.session() as s:
        camp = s.scalar(select(Campaign).where(Campaign.name == name))
        rounds = list(s.scalars(select(Round).where(Round.campaign_id == camp.id).order_by(Round.index)))
        for rnd in rounds:
            cold = is_cold_start(rnd)
            if (cold and rnd.state not in SETTLED) or (not cold and rnd.metrics is None):
                break  # in progress: nothing of it, nor of any later round, is recorded
            data, weights = round_data(cat, camp, rnd, prov, log=log)
            rec = records.read_round(name, rnd.index)
            if isinstance(rec, Incomplete):
                log(f"{rec.folder}: incomplete record ({rec.why}); moved aside, recorded again")
                rec = None
            if rec is None:
                rec = records.write_round(name, rnd.index, data, weights)
                added += 1
            else:
                _check_same(rec, data)
            picks = _picks(s, rnd)
            _check_picks(rec, picks)
            if rnd.state in SETTLED and picks and rec.picks is None:
                rec = records.write_part(rec, PICKS, {"picks": picks, "stop": (rnd.metrics or {}).get("stop"),
                                                      "timings": dict(rnd.timings or {})})
                added += 1
            elif rnd.state == "done" and not picks and rec.done is None and rec.picks is None:
                rec = records.write_part(rec, DONE, {"stop": (rnd.metrics or {}).get("stop"),
                                                     "timings": dict(rnd.timings or {})})
                added += 1
    return added
