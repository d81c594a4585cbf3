"""Rebuilding an experiment's catalog from its records: a fresh clone carries the experiment on.

`restore` rebuilds each campaign that has no round in the catalog but complete round records
(`pipelines.experiment_records`), without training anything:

1. its rounds' models go back into the runs folder from the recorded weights
   (`round-K/model/checkpoints/NAME/`: the generator, its metadata, LATEST and BEST, the
   calibration) with the codes each trained on (`data/train.json`); a runs folder already there
   for the campaign is left beside, renamed `CAMPAIGN.before-restore-<UTC time>`;
2. the materials its finished rounds picked are measured (imported from the library, as the
   simulated lab does);
3. one transaction adds its rounds (metrics, timings, each round's Checkpoint row) and their
   selections, each round done, but the last: that one waits for its picks to be measured
   (awaiting_labels), is done (final, or stopped), or, where it was recorded before it picked (a
   round killed while scoring, or a final round whose campaign has since been given more
   budgets), has its model and is scored again (scoring: σ of the same model, the same picks).

The rounds restored are those recorded complete from round 0 on, each but the last with its
picks; a round recorded before it picked whose weights were not recorded (over WEIGHTS_MAX) is
not restored, and trains again.  Where the catalog holds a campaign's rounds already, the
records must not be ahead of it (`check_not_behind`).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from sqlalchemy import func, select

from catalog.db import Catalog, shown
from catalog.models import Campaign, Checkpoint, Material, Round, Selection
from pipelines.experiment_records import Incomplete, Records, RoundRecord
from pipelines.experiment_sync import RecordsDisagree
from pipelines.importing import import_measurements
from pipelines.simulate_lab import INSTRUMENT
from pipelines.workspace import model_dir, round_dir, runs_dir, stored_run
from umat_al.checkpoint import BEST, CALIBRATION, CHECKPOINTS, GENERATOR_FILE, LATEST, META_FILE, write_json_atomic
from umat_al.io import atomic, atomic_bytes, publish_dir, stage_dir

Log = Callable[[str], None]


def _stopped(rec: RoundRecord) -> bool:
    return bool(((rec.done or rec.picks or {}).get("stop") or {}).get("stop"))


def _state(rec: RoundRecord, last_budget: float) -> str | None:
    """The state a restored last round takes (None: it cannot be restored without training)."""
    if rec.picks is not None:
        return "awaiting_labels"
    if rec.done is not None and (_stopped(rec) or rec.data["budget"] >= last_budget):
        return "done"
    return "scoring" if rec.weights is not None else None


def plan(records: Records, name: str, budgets: list[float], *, log: Log) -> list[tuple[RoundRecord, str]]:
    """(record, state) of each round of campaign `name` to restore, in order."""
    recs: list[RoundRecord] = []
    for rec in records.rounds(name):
        if isinstance(rec, Incomplete):
            log(f"{rec.folder}: incomplete record ({rec.why}); that round is done again")
            break
        recs.append(rec)
        if rec.picks is None:
            break
    while recs and (state := _state(recs[-1], max(budgets))) is None:
        log(f"{recs[-1].folder}: recorded before it picked and without its weights; that round trains again")
        recs.pop()
    return [(rec, "done") for rec in recs[:-1]] + ([(recs[-1], state)] if recs else [])


def _stamp() -> str:
    return f"{datetime.now(timezone.utc):%Y%m%dT%H%M%S%fZ}"


def _place_model(cat: Catalog, name: str, rec: RoundRecord) -> Path:
    """The round's run folder with its recorded checkpoint (generator, metadata, pointers, calibration)."""
    model = rec.data["model"]
    run = model_dir(cat, name, rec.index)
    run.parent.mkdir(parents=True, exist_ok=True)
    tmp = stage_dir(run)
    folder = tmp / CHECKPOINTS / model["checkpoint"]
    folder.mkdir(parents=True)
    atomic(folder / GENERATOR_FILE, lambda t: Path(t).write_bytes(rec.weights.read_bytes()))
    write_json_atomic(folder / META_FILE, model["meta"])
    pointers = [LATEST, BEST] if str(model["checkpoint"]).startswith("best") else [LATEST]
    for pointer in pointers:
        atomic_bytes(tmp / CHECKPOINTS / pointer, f"{model['checkpoint']}\n".encode())
    if model.get("history") is not None:
        write_json_atomic(tmp / "history.json", model["history"])
    calibration = (rec.data.get("metrics") or {}).get("calibration")
    if calibration is not None:
        write_json_atomic(tmp / CALIBRATION, calibration)
    publish_dir(tmp, run, fsync=True)
    return run


def _metrics(rec: RoundRecord, stored: str | None) -> dict[str, Any] | None:
    """Round.metrics as the round left them: the evaluation's, with what picking added."""
    metrics = rec.data.get("metrics")
    if metrics is None:
        return None
    out = dict(metrics)
    stop = (rec.picks or rec.done or {}).get("stop")
    if stop is not None:
        out["stop"] = stop
    picked = set(rec.picked)
    if picked and isinstance(out.get("embedding"), dict):
        out["embedding"] = {**out["embedding"], "points": [{**p, "picked": p["code"] in picked}
                                                           for p in out["embedding"].get("points", [])]}
    if isinstance(out.get("model"), dict) and stored is not None:
        out["model"] = {**out["model"], "checkpoint": stored}
    return out


def _set_aside_runs(cat: Catalog, name: str, log: Log) -> None:
    """A runs folder of the campaign from another catalog: renamed, never mixed with the restored one."""
    folder = round_dir(cat, name, 0).parent
    if folder.exists():
        dest = folder.with_name(f"{folder.name}.before-restore-{_stamp()}")
        os.replace(folder, dest)
        log(f"{folder}: from another catalog; set aside as {dest.name}")


def _measure(cat: Catalog, manifest: Path, codes: list[str]) -> None:
    if codes:
        import_measurements(cat, [manifest.parent / _maps_of(manifest)[c] for c in codes], manifest=manifest,
                            codes=codes, instrument=INSTRUMENT, actor="experiment")


def _maps_of(manifest: Path) -> dict[str, str]:
    import csv

    with open(manifest, newline="", encoding="utf-8-sig") as fh:
        return {(r.get("code") or "").strip(): (r.get("maps") or "").strip() for r in csv.DictReader(fh)}


def _add_rounds(cat: Catalog, name: str, steps: list[tuple[RoundRecord, str, Path | None]]) -> None:
    """One transaction: the campaign's restored rounds, their Checkpoint rows and selections."""
    now = datetime.now(timezone.utc)
    with cat.transaction(actor="experiment") as tx:
        s = tx.session
        camp = s.scalar(select(Campaign).where(Campaign.name == name))
        for rec, state, run in steps:
            rnd = Round(campaign_id=camp.id, index=rec.index, budget=rec.data["budget"], strategy=rec.data["strategy"],
                        state=state, metrics=_metrics(rec, stored_run(cat, run) if run else None),
                        timings=dict((rec.picks or rec.done or {}).get("timings") or rec.data.get("timings") or {}),
                        finished_at=now if state == "done" else None)
            s.add(rnd)
            s.flush()
            model = rec.data.get("model")
            if run is not None:
                ck = Checkpoint(campaign_id=camp.id, round_id=rnd.id, path=stored_run(cat, run), sha256=model["sha256"],
                                preset=model["preset"], step=model["step"], config=model["config"])
                s.add(ck)
                s.flush()
                rnd.checkpoint_id = ck.id
            ids = dict(s.execute(select(Material.code, Material.id).where(Material.code.in_(rec.picked))).all())
            for p in (rec.picks or {}).get("picks", []):
                measured = state == "done"
                s.add(Selection(round_id=rnd.id, material_id=ids[p["code"]], rank=p["rank"], score=p["score"],
                                reason=p["reason"], status="measured" if measured else "requested",
                                status_reason="measurement found in the catalog" if measured else None))
            tx.event("experiment.restored", f"{name}/{rec.index}", state=state, records=str(rec.folder),
                     model=str(run) if run else None)


def restore_campaign(cat: Catalog, records: Records, name: str, manifest: Path, *, log: Log) -> int:
    """Rebuild campaign `name` (in the catalog, with no rounds) from its records; the rounds restored."""
    with cat.session() as s:
        camp = s.scalar(select(Campaign).where(Campaign.name == name))
        budgets = [float(b) for b in camp.budgets]
    todo = plan(records, name, budgets, log=log)
    if not todo:
        return 0
    _set_aside_runs(cat, name, log)
    steps = []
    for rec, state in todo:
        run = _place_model(cat, name, rec) if rec.weights is not None else None
        if rec.data.get("train_codes") is not None:
            data = round_dir(cat, name, rec.index) / "data"
            data.mkdir(parents=True, exist_ok=True)
            write_json_atomic(data / "train.json", {"codes": rec.data["train_codes"]})
        steps.append((rec, state, run))
    _measure(cat, manifest, [c for rec, state, _ in steps if state == "done" for c in rec.picked])
    _add_rounds(cat, name, steps)
    last, state, _ = steps[-1]
    log(f"campaign {name}: rebuilt rounds 0–{last.index} from {records.root} (nothing trained); round "
        f"{last.index} is {state}")
    return len(steps)


def check_not_behind(cat: Catalog, records: Records, name: str) -> None:
    """Refuse a catalog whose campaign has fewer rounds than its records: carried further elsewhere."""
    with cat.session() as s:
        camp = s.scalar(select(Campaign).where(Campaign.name == name))
        top = s.scalar(select(func.max(Round.index)).where(Round.campaign_id == camp.id))
        budgets = [float(b) for b in camp.budgets]
    recorded = [rec.index for rec, _ in plan(records, name, budgets, log=lambda _: None)]  # what a rebuild takes
    if top is not None and recorded and max(recorded) > top:
        raise RecordsDisagree(f"{records.round_folder(name, max(recorded))}: the records hold campaign {name} up to "
                              f"round {max(recorded)}, the catalog {shown(cat.url)} up to round {top}: they were "
                              f"carried further elsewhere; carry on with a new --db (rebuilt from the records)")


def restore(cat: Catalog, records: Records, campaigns: list[str], manifest: Path, *, log: Log) -> int:
    """Rebuild every campaign of `campaigns` that has no round in the catalog from its records; check
    the others are not behind them.  The rounds restored."""
    done = 0
    for name in campaigns:
        with cat.session() as s:
            camp = s.scalar(select(Campaign).where(Campaign.name == name))
            empty = s.scalar(select(func.count()).select_from(Round).where(Round.campaign_id == camp.id)) == 0
        if empty:
            done += restore_campaign(cat, records, name, manifest, log=log)
        else:
            check_not_behind(cat, records, name)
    if done:
        log(f"{done} rounds rebuilt from the records; runs folder {runs_dir(cat)}")
    return done


def restore_split(cat: Catalog, recorded: list[str], added: set[str], where: Path) -> None:
    """Give the materials the test split the records hold, where they were created just now (a
    catalog rebuilt from the records); a catalog whose older materials split otherwise is refused."""
    with cat.session() as s:
        split = dict(s.execute(select(Material.code, Material.split)).all())
    want = set(recorded)
    change = sorted(c for c in split if (c in want) != (split[c] == "test"))
    if not change:
        return
    older = [c for c in change if c not in added]
    if older:
        raise RecordsDisagree(f"{shown(cat.url)}: its test split differs from the one {where} records (e.g. "
                              f"{', '.join(older[:3])}); run the experiment on a catalog of its own (a new --db "
                              f"takes the recorded split)")
    with cat.transaction(actor="experiment") as tx:
        for m in tx.session.scalars(select(Material).where(Material.code.in_(change))):
            m.split = "test" if m.code in want else "pool"
        tx.event("experiment.split_restored", str(where), test=sorted(want), changed=change)
