"""The round state machine: what `umat-al round run` does, one step at a time, restartably.

A round moves through  training → scoring → selecting → awaiting_labels → done,  each state
stored in the catalog before the work of the next begins:

- training: train on every labelled pool material (resuming from the run's last checkpoint),
  then evaluate on the test split; the checkpoint row, then the metrics, are each committed
  in one transaction.
- scoring: σ_BRDF and per-map σ of every unlabelled pool scan, committed in batches; scans
  already scored for the round are skipped, so a restart carries on where it stopped.
- selecting: first the campaign's stopping rule (pipelines.stopping) on the evaluated rounds
  and the σ_BRDF of the unmeasured scans, its verdict kept in Round.metrics["stop"] in one
  transaction; where it stops the campaign, the same transaction moves the round to done and
  nothing is picked (the campaign is then finished).  Else pick enough materials to reach the
  next budget, in one transaction.
- awaiting_labels: wait until every request is measured (imported) or skipped.
- done: the next round (next budget) is created in the same transaction.

The round of the last budget trains, evaluates and scores, and is done without selecting.
A campaign whose pool has fewer labelled materials than its first budget starts with a cold
start round (strategy ``cold_start``, or ``cold_start_typiclust`` where the campaign's
`cold_start` setting is "typiclust"): selecting → awaiting_labels → done, no model, a seeded
random pick stratified by family (or one typical scan of each of k clusters of the pool).

`run` holds the campaign's lease (see pipelines.lease) and keeps stepping until it has to
wait for labels or the campaign is finished; run again at once, it changes nothing.
"""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import datetime, timezone
from typing import Any

from sqlalchemy import select, update

from catalog.db import Catalog
from catalog.models import Campaign, Family, Material, Measurement, Round, Scan, Score, Selection
from pipelines import jobs, lease as leases, selecting, stopping
from pipelines.campaigns import (check_budgets, current_round, get_campaign, is_cold_start, is_final, is_finished,
                                 next_budget, pool, stop_of, stop_rule, target_count)
from pipelines.formatting import json_safe
from pipelines.progress import training_progress
from pipelines.recipe import setting
from pipelines.report import write_round_report
from pipelines.round_metrics import round_calibration
from pipelines.workspace import drop_report, report_written, thumb_path
from umat_al.calibration import expected_error
from umat_al.errors import UmatError
from umat_al.strategies import cold_start_name

#: A run takes a handful of steps per round; far more means a step that does not advance.
MAX_STEPS = 100

Log = Callable[[str], None]


@dataclass
class RunResult:
    """What one `round run` did and where the campaign stands now."""

    campaign: str
    actions: list[str] = field(default_factory=list)
    round: int | None = None
    state: str | None = None
    waiting_for: list[str] = field(default_factory=list)
    finished: bool = False
    stopped: dict[str, Any] | None = None  # where and why the stopping rule stopped the campaign
    took_over: str | None = None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


def _first_round(cat: Catalog, step: jobs.Step) -> str:
    """Round 0: a cold start when too few pool materials are labelled, else training."""
    with cat.transaction(actor=step.actor) as tx:
        step.lease.fence(tx.session)
        s = tx.session
        camp = s.get(Campaign, step.campaign_id)
        if current_round(s, camp) is not None:
            return "round 0 exists"
        p = pool(s, camp)
        first = min(camp.budgets)
        cold = len(p.labeled) < target_count(first, p.size)
        rnd = Round(campaign_id=camp.id, index=0, budget=first,
                    strategy=cold_start_name(setting(camp, "cold_start")) if cold else camp.strategy,
                    state="selecting" if cold else "training", timings={})
        s.add(rnd)
        s.flush()
        tx.event("round.start", f"{camp.name}/0", budget=first, state=rnd.state, strategy=rnd.strategy,
                 labeled=len(p.labeled), pool=p.size)
    return (f"round 0: cold start ({len(p.labeled)} of {p.size} pool materials labelled, "
            f"{first:g}% means {target_count(first, p.size)})" if cold
            else f"round 0: training at {first:g}% ({len(p.labeled)} labelled)")


def _settle(cat: Catalog, step: jobs.Step) -> tuple[str | None, list[str]]:
    """In awaiting_labels: mark requests whose material is measured; finish the round if none is left.

    Returns (what was done or None, codes still awaited).
    """
    with cat.session() as s:
        rnd = s.get(Round, step.round_id)
        rows = s.execute(select(Selection.id, Material.code, Measurement.id)
                         .join(Material, Selection.material_id == Material.id)
                         .outerjoin(Measurement, Measurement.material_id == Material.id)
                         .where(Selection.round_id == rnd.id, Selection.status == "requested")
                         .order_by(Selection.rank)).all()
    measured = sorted({sid for sid, _, mid in rows if mid is not None})
    waiting = list(dict.fromkeys(code for _, code, mid in rows if mid is None))
    if waiting and not measured:
        return None, waiting
    now = datetime.now(timezone.utc)
    with cat.transaction(actor=step.actor) as tx:
        step.lease.fence(tx.session)
        s = tx.session
        for sel in s.scalars(select(Selection).where(Selection.id.in_(measured), Selection.status == "requested")):
            sel.status, sel.updated_at = "measured", now
            sel.status_reason = sel.status_reason or "measurement found in the catalog"
            tx.event("selection.measured", sel.material.code, round_id=sel.round_id)
        if waiting:
            return f"{len(measured)} requests found measured", waiting
        camp, rnd = s.get(Campaign, step.campaign_id), s.get(Round, step.round_id)
        rnd.state, rnd.finished_at = "done", now
        tx.event("round.state", f"{camp.name}/{rnd.index}", state="done")
        budget = next_budget(camp, rnd)
        s.add(Round(campaign_id=camp.id, index=rnd.index + 1, budget=budget, strategy=camp.strategy,
                    state="training", timings={}))
        tx.event("round.start", f"{camp.name}/{rnd.index + 1}", budget=budget, state="training",
                 strategy=camp.strategy)
    return f"round {step.index} done; round {step.index + 1} starts at {budget:g}%", []


def _report(cat: Catalog, step: jobs.Step, rnd: Round, reported: set[int]) -> str | None:
    """Write the round's report if it is not whole (missing, or its page lost to a write killed
    between the two files; evaluated rounds only; once per run)."""
    if rnd.metrics is None or rnd.id in reported or report_written(cat, step.campaign, rnd.index):
        return None
    reported.add(rnd.id)
    path = write_round_report(cat, rnd.id)
    return f"report: {path}"


def _judge(cat: Catalog, step: jobs.Step) -> str:
    """Before a scored round picks: the campaign's stopping rule on its evaluated rounds so far and
    the σ_BRDF of the unmeasured pool scans (pipelines.stopping).  One transaction keeps the verdict
    in Round.metrics["stop"]; where it stops, the same one moves the round to done, picking nothing.
    A report written by hand before the stop is dropped first, so that the done round's is written
    anew; killed anywhere, a run again judges the same rounds and scores the same way."""
    with cat.session() as s:
        camp, rnd = s.get(Campaign, step.campaign_id), s.get(Round, step.round_id)
        rounds = [stopping.Evaluated(r.index, r.budget, (r.metrics.get("test") or {}).get("l_brdf"))
                  for r in s.scalars(select(Round).where(Round.campaign_id == camp.id, Round.index <= rnd.index)
                                     .order_by(Round.index)) if r.metrics]
        sigmas = list(s.scalars(select(Score.sigma_brdf).join(Scan, Score.scan_id == Scan.id)
                                .where(Score.round_id == rnd.id, Scan.material_id.in_(list(pool(s, camp).unlabeled)))))
        verdict = stopping.judge(rounds, round_calibration(rnd.metrics), sigmas,
                                 min_improvement=setting(camp, "min_improvement"),
                                 target=setting(camp, "target_lbrdf"),
                                 why_uncalibrated=((rnd.metrics or {}).get("calibration") or {}).get("why_not"))
    if verdict.stop:
        drop_report(cat, step.campaign, step.index)
    with cat.transaction(actor=step.actor) as tx:
        step.lease.fence(tx.session)
        r = tx.session.get(Round, step.round_id)
        r.metrics = {**(r.metrics or {}), "stop": json_safe(verdict.as_dict())}
        if verdict.stop:
            r.state, r.finished_at = "done", datetime.now(timezone.utc)
            tx.event("campaign.stop", step.campaign, round=r.index, budget=r.budget, rule=verdict.rule,
                     why=verdict.why)
            tx.event("round.state", f"{step.campaign}/{r.index}", state="done", stopped=verdict.rule)
    if verdict.stop:
        return f"round {step.index}: the campaign stops here by its stopping rule: {verdict.why}; nothing picked"
    return f"round {step.index}: stopping rule: carry on ({verdict.why})"


def _record_error(cat: Catalog, round_id: int, message: str | None) -> None:
    """Keep (or clear) the round's last error for `round status`: one UPDATE, its own transaction."""
    with cat.session() as s:
        s.execute(update(Round).where(Round.id == round_id).values(error=message)
                  .execution_options(synchronize_session=False))


def run(cat: Catalog, campaign: str | None = None, *, log: Log = lambda _: None,
        holder: str | None = None, progress: bool = False) -> RunResult:
    """Do whatever the campaign's current state needs, until it waits for labels or is finished.

    Raises CampaignBusy (exit code 75) at once if another live process holds the campaign.
    """
    with cat.session() as s:
        name = get_campaign(s, campaign).name
    with leases.acquire(cat, name, holder=holder) as lease:
        result = RunResult(campaign=name, took_over=lease.previous)
        reported: set[int] = set()
        if lease.previous:
            with cat.transaction(actor=leases.holder_name(lease.holder)) as tx:
                tx.event("lease.takeover", name, previous=lease.previous)
            log(f"took over the lease of {lease.previous} (expired or gone)")
        for _ in range(MAX_STEPS):
            with cat.session() as s:
                camp = s.get(Campaign, lease.campaign_id)
                rnd = current_round(s, camp)
            step = jobs.Step(cat=cat, lease=lease, campaign=name, campaign_id=camp.id,
                             round_id=rnd.id if rnd else 0, index=rnd.index if rnd else 0,
                             actor=leases.holder_name(lease.holder), log=log, progress=progress)
            if rnd is None:
                did = _first_round(cat, step)
            else:
                result.round, result.state = rnd.index, rnd.state
                try:
                    did = _advance(cat, step, camp, rnd, result, reported)
                except leases.LeaseLost:
                    raise
                except Exception as e:
                    _record_error(cat, rnd.id, f"{type(e).__name__}: {e}")
                    raise
                if rnd.error and did:
                    _record_error(cat, rnd.id, None)
            if did is None:
                break
            result.actions.append(did)
            for line in did.splitlines():  # a step's warnings follow its message, a line each
                log(line)
        else:
            raise UmatError(f"campaign {name}: {MAX_STEPS} steps without reaching a wait; the round is "
                            f"stuck in state {rnd.state!r} (see `umat-al round status`); please report this")
        with cat.session() as s:
            camp = s.get(Campaign, lease.campaign_id)
            rnd = current_round(s, camp)
            result.round, result.state = rnd.index, rnd.state
            result.finished, result.stopped = is_finished(camp, rnd), stop_of(rnd)
    return result


def _timed(message: str, t0: float) -> str:
    """A step's message with the seconds since `t0` after its first line (the lines after it are
    warnings: `warning: …`)."""
    first, *rest = message.split("\n")
    return "\n".join([f"{first} ({time.perf_counter() - t0:.1f} s)", *rest])


def _advance(cat: Catalog, step: jobs.Step, camp: Campaign, rnd: Round, result: RunResult,
             reported: set[int]) -> str | None:
    """One step of the round's state; None when there is nothing to do now."""
    t0 = time.perf_counter()
    if rnd.state == "training":
        if rnd.checkpoint_id is None:
            return _timed(jobs.train(step), t0)
        return _timed(jobs.evaluate(step), t0)
    if rnd.state == "scoring":
        return _timed(jobs.score(step, final=is_final(camp, rnd)), t0)
    if rnd.state == "selecting":
        if setting(camp, "stopping") and not is_cold_start(rnd) and "stop" not in (rnd.metrics or {}):
            return _judge(cat, step)
        return selecting.pick(step, budget=next_budget(camp, rnd))
    if rnd.state == "awaiting_labels":
        report = _report(cat, step, rnd, reported)
        if report:
            return report
        did, waiting = _settle(cat, step)
        result.waiting_for = waiting
        return did
    if rnd.state == "done":
        return _report(cat, step, rnd, reported)
    return None  # 'failed': left for a person to look at (`umat-al round status`)


# --- what curators and cron read -----------------------------------------------------------------

@dataclass(frozen=True)
class WorkItem:
    """One line of the worklist: what to measure next, and why."""

    code: str
    family: str
    rank: int
    sigma_brdf: float | None
    reason: str
    thumbnail: str | None
    round: int
    expected_l_brdf: float | None = None  # σ_BRDF read as an error by its round's calibration
    expected_low: float | None = None  # the calibration's interval (its `level`, 80%)
    expected_high: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


#: The columns of the worklist as CSV (`umat-al next --format csv`, the served worklist.csv).
CSV_COLUMNS = ("code", "family", "rank", "sigma_brdf", "expected_l_brdf", "expected_low", "expected_high",
               "reason", "thumbnail", "round")


def worklist_csv(items: list[WorkItem]) -> str:
    """The worklist as CSV: CSV_COLUMNS, numbers to 6 significant digits, empty where there is none."""
    out = io.StringIO()
    writer = csv.writer(out)
    writer.writerow(CSV_COLUMNS)
    for i in items:
        writer.writerow([i.code, i.family, i.rank,
                         *("" if v is None else f"{v:.6g}"
                           for v in (i.sigma_brdf, i.expected_l_brdf, i.expected_low, i.expected_high)),
                         i.reason, i.thumbnail or "", i.round])
    return out.getvalue()


def worklist(cat: Catalog, campaign: str | None = None, *, k: int | None = None) -> tuple[str, list[WorkItem]]:
    """The campaign's requested materials, best first (the first `k`)."""
    with cat.session() as s:
        camp = get_campaign(s, campaign)
        p = pool(s, camp)
        if k is not None and k < 1:
            raise UmatError(f"--k {k}: ask for at least 1 material")
        if k is not None and k > len(p.unlabeled):
            raise UmatError(f"--k {k} is more than the {len(p.unlabeled)} unmeasured pool materials "
                            f"of campaign {camp.name}")
        rows = s.execute(select(Selection, Material.code, Family.name, Round.index, Round.id)
                         .join(Material, Selection.material_id == Material.id)
                         .join(Family, Material.family_id == Family.id)
                         .join(Round, Selection.round_id == Round.id)
                         .where(Round.campaign_id == camp.id, Selection.status == "requested")
                         .order_by(Round.index, Selection.rank)).all()
        sigma = {(rid, code): v for rid, code, v in s.execute(
            select(Score.round_id, Material.code, Score.sigma_brdf).join(Scan, Score.scan_id == Scan.id)
            .join(Material, Scan.material_id == Material.id)
            .where(Score.round_id.in_({rid for *_, rid in rows})))}
        calibrations = {rid: round_calibration(s.get(Round, rid).metrics) for rid in {rid for *_, rid in rows}}
        items = []
        for sel, code, fam, index, rid in rows:
            thumb = thumb_path(cat, camp.name, index, code)
            value = sigma.get((rid, code))
            items.append(WorkItem(code, fam, sel.rank, value, sel.reason, str(thumb) if thumb.is_file() else None,
                                  index, *expected_error(calibrations[rid], value)))
        return camp.name, items[:k] if k is not None else items


def extend(cat: Catalog, campaign: str, budgets: list[float], *, holder: str | None = None,
           actor: str = "cli") -> str:
    """Append `budgets` to a campaign's schedule, under its lease (CampaignBusy while a run holds it).

    A campaign whose final round is done goes on: that round has scored the unmeasured pool
    already, so it goes back to selecting and picks for the first new budget at the next
    `round run` (its report, written without picks, is dropped to be written again with them).
    Refused, with nothing changed: a campaign its stopping rule stopped, and budgets that do not
    all lie above the schedule's last.  Returns what was done."""
    if not budgets:
        raise UmatError("give the budgets to add, e.g. --budgets 40,60")
    with cat.session() as s:
        name = get_campaign(s, campaign).name
    with leases.acquire(cat, name, holder=holder) as lease:
        with cat.transaction(actor=actor) as tx:
            lease.fence(tx.session)
            camp = tx.session.get(Campaign, lease.campaign_id)
            rnd = current_round(tx.session, camp)
            stop = stop_of(rnd)
            if stop is not None:
                raise UmatError(f"campaign {name} was stopped by its stopping rule at round {stop['round']} "
                                f"({stop.get('why')}); make a new campaign to measure more")
            old = [float(b) for b in camp.budgets]
            try:
                new = check_budgets(old + [float(b) for b in budgets])
            except UmatError as e:
                raise type(e)(f"campaign {name} (budgets {','.join(f'{b:g}' for b in old)}): {e}") from None
            reopen = rnd is not None and rnd.state == "done" and is_final(camp, rnd)
            camp.budgets = new
            tx.event("campaign.extend", name, budgets=new, previous=old)
            if reopen:
                rnd.state, rnd.finished_at = "selecting", None
                tx.event("round.state", f"{name}/{rnd.index}", state="selecting", extended=True)
        shown = ",".join(f"{b:g}" for b in new)
        if not reopen:
            return f"campaign {name}: budgets {shown}"
        drop_report(cat, name, rnd.index)
        return (f"campaign {name}: budgets {shown}; round {rnd.index} picks for {min(budgets):g}% at the next "
                f"`umat-al round run`")


def skip(cat: Catalog, code: str, *, reason: str, campaign: str | None = None, actor: str = "cli") -> str:
    """Mark a requested material as not measurable; the next round picks a replacement."""
    if not reason.strip():
        raise UmatError("give a --reason (it is kept with the selection for whoever reads the round)")
    with cat.transaction(actor=actor) as tx:
        s = tx.session
        camp = get_campaign(s, campaign)
        mat = s.scalar(select(Material).where(Material.code == code))
        if mat is None:
            raise UmatError(f"no material with code {code!r}")
        sel = s.scalar(select(Selection).join(Round, Selection.round_id == Round.id)
                       .where(Round.campaign_id == camp.id, Selection.material_id == mat.id)
                       .order_by(Round.index.desc()).limit(1))
        if sel is None or sel.status != "requested":
            state = "never requested" if sel is None else f"already {sel.status}"
            raise UmatError(f"{code} is not on campaign {camp.name}'s worklist ({state}); "
                            f"`umat-al next` lists what is requested")
        sel.status, sel.status_reason = "skipped", reason.strip()
        sel.updated_at = datetime.now(timezone.utc)
        tx.event("selection.skipped", code, campaign=camp.name, round_id=sel.round_id, reason=reason.strip())
        return camp.name


def status(cat: Catalog, campaign: str | None = None) -> dict[str, Any]:
    """Where a campaign stands: its rounds, the current one's state and requests, the lease, and
    for a round in training how far its trainer is (`pipelines.progress`)."""
    with cat.session() as s:
        camp = get_campaign(s, campaign)
        rounds = list(s.scalars(select(Round).where(Round.campaign_id == camp.id).order_by(Round.index)))
        rnd = rounds[-1] if rounds else None
        counts = {"requested": 0, "measured": 0, "skipped": 0}
        waiting: list[str] = []
        if rnd is not None:
            for sel, code in s.execute(select(Selection, Material.code).join(Material)
                                       .where(Selection.round_id == rnd.id).order_by(Selection.rank)):
                counts[sel.status] += 1
                if sel.status == "requested":
                    waiting.append(code)
        p = pool(s, camp)

        def brief(r: Round) -> dict[str, Any]:
            test = (r.metrics or {}).get("test") or {}
            return {"index": r.index, "budget": r.budget, "strategy": r.strategy, "state": r.state,
                    "n_train": (r.metrics or {}).get("n_train"), "l_brdf": test.get("l_brdf"),
                    "angular_deg": test.get("angular_deg"), "timings": r.timings or {}, "error": r.error}

        training = rnd is not None and rnd.state == "training"
        return {"campaign": camp.name, "strategy": camp.strategy, "budgets": list(camp.budgets),
                "round": rnd.index if rnd else None, "budget": rnd.budget if rnd else None,
                "state": rnd.state if rnd else "new", "error": rnd.error if rnd else None,
                "campaign_done": is_finished(camp, rnd), "stopped": stop_of(rnd), "stop_rule": stop_rule(camp),
                "labeled": len(p.labeled), "pool": p.size, "selections": counts, "waiting_for": waiting,
                "lease": {"holder": leases.holder_name(camp.lease_holder),
                          "since": camp.lease_acquired_at.isoformat() if camp.lease_acquired_at else None,
                          "expires": camp.lease_expires_at.isoformat() if camp.lease_expires_at else None},
                "rounds": [brief(r) for r in rounds],
                "training_progress": training_progress(cat, camp.name, rnd.index) if training else None}
