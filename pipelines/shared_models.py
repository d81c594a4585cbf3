"""Reusing a sibling campaign's trained round model instead of training the very same one again.

In an experiment the campaigns of one seed differ only in their strategy.  Where two of them
train a round on the very same materials (the first round, on the shared cold start; the
last, on the whole pool), training is the same seeded computation and gives the same model.
`adopt` puts a copy of the sibling's finished run directory where the campaign's round will
train (`model_dir`) before `round run` gets there.  To the round state machine that is a run
which finished training and was stopped before its Checkpoint row was committed, a case
`jobs.train` already handles: it resumes the run, finds the last step reached, trains
nothing, checks the run's recorded configuration and data against its own, and commits the
row.  Where they differ (a training set that changed meanwhile, a training recipe that
records something campaign-specific), `jobs.train` moves the copy aside and trains from
scratch: a reuse can cost time, never give a round a model of other data.

A warm-started campaign (`--warm-start`) trains only its first model from scratch: that one is
shared like any other; every later round starts from the campaign's own previous model, so none is.

Evaluation is not shared: it is a step of each campaign's own round.  Scoring takes a sibling's
scores where the model and σ settings are the same (`pipelines.jobs.score`).
Checkpoint files (written once, replaced only by rename, never changed in place) are hard
links to the sibling's where the file system allows; everything else is copied.  Each reuse
is an `experiment.model_reused` event in the catalog.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path

from sqlalchemy import select

from catalog.db import Catalog
from catalog.models import Campaign, Checkpoint, Event, Material, Round, Selection
from pipelines import lease as leases
from pipelines.campaigns import is_cold_start, next_budget, pool, target_count
from pipelines.workspace import model_dir, round_dir, run_folder
from umat_al.checkpoint import CHECKPOINTS
from umat_al.checkpoint import find as find_checkpoint
from umat_al.errors import BadCheckpoint
from umat_al.io import publish_dir, stage_dir

REUSED = "experiment.model_reused"
#: How often a campaign waiting for a sibling's model looks again (seconds).
POLL_S = 5.0


@dataclass(frozen=True)
class Upcoming:
    """A training a campaign will do, known before it starts: its round, budget and materials."""

    campaign: str
    index: int
    budget: float
    codes: frozenset[str]


@dataclass(frozen=True)
class SiblingRound:
    """A sibling's round that trains (or trained) on the same materials with the same recipe."""

    campaign: str
    state: str
    model: Path | None     # its committed model (run directory), once trained
    leased: bool           # a process holds the sibling's lease now


def _frozen_codes(cat: Catalog, campaign: str, index: int) -> frozenset[str] | None:
    """The codes a round trains on, as its first training try froze them (None before that)."""
    try:
        return frozenset(json.loads((round_dir(cat, campaign, index) / "data" / "train.json").read_text())["codes"])
    except (OSError, ValueError, KeyError, TypeError):
        return None


def _picks(s, campaign_id: int, index: int) -> frozenset[str]:
    """The codes round `index` of a campaign requested (not skipped)."""
    return frozenset(s.scalars(select(Material.code).join(Selection, Selection.material_id == Material.id)
                               .join(Round, Selection.round_id == Round.id)
                               .where(Round.campaign_id == campaign_id, Round.index == index,
                                      Selection.status != "skipped")))


def _cold_start_picks(s, camp: Campaign, siblings: list[str]) -> frozenset[str] | None:
    """The campaign's cold-start pick: its own once made, else a sibling's (the same seeded pick)."""
    for c in [camp, *(s.scalar(select(Campaign).where(Campaign.name == n)) for n in siblings)]:
        first = s.scalar(select(Round).where(Round.campaign_id == c.id, Round.index == 0)) if c is not None else None
        if first is not None and is_cold_start(first) and first.budget == min(camp.budgets) \
                and (c is camp or _same_recipe(camp, c)):
            return _picks(s, c.id, 0) or None
    return None


def _planned(s, camp: Campaign, siblings: list[str]) -> dict[int, tuple[float, frozenset[str] | None]]:
    """The trainings of the campaign whose materials are known before `round run` gets to them:
    index -> (budget, codes).

    The first round after a cold start trains on the cold-start pick; a last budget that is the
    whole pool trains on the whole pool; the current round in training, or the round after one
    whose requests are all measured, on the labelled materials.
    """
    rounds = {r.index: r for r in s.scalars(select(Round).where(Round.campaign_id == camp.id))}
    p = pool(s, camp)
    budgets = sorted(camp.budgets)
    cold = is_cold_start(rounds[0]) if 0 in rounds else len(p.labeled) < target_count(budgets[0], p.size)
    plan: dict[int, tuple[float, frozenset[str] | None]] = {}
    if cold:
        plan[1] = (budgets[0], _cold_start_picks(s, camp, siblings))
    if target_count(budgets[-1], p.size) == p.size and not p.skipped:
        plan[len(budgets) - (0 if cold else 1)] = (budgets[-1], frozenset(p.code.values()))
    labeled = frozenset(p.code[mid] for mid in p.labeled)
    current = max(rounds.values(), key=lambda r: r.index) if rounds else None
    if current is not None and current.state == "training":
        plan[current.index] = (current.budget, labeled)
    elif current is not None and current.state == "awaiting_labels" and not p.requested:
        budget = next_budget(camp, current)
        if budget is not None:
            plan[current.index + 1] = (budget, labeled)
    return {i: v for i, v in plan.items() if i not in rounds
            or (rounds[i].state == "training" and rounds[i].checkpoint_id is None)}


def upcoming(cat: Catalog, name: str, siblings: list[str] = ()) -> list[Upcoming]:
    """The trainings campaign `name` will do whose materials are known now and that have not
    started (no model directory yet), next first.

    Materials of a round that began training are the ones it froze; `siblings` (campaigns of
    the same seed) tell the cold-start pick before the campaign has made its own.
    """
    with cat.session() as s:
        camp = s.scalar(select(Campaign).where(Campaign.name == name))
        if camp is None:
            return []
        plan = _planned(s, camp, list(siblings))
        if camp.warm_start:  # only its first model is trained from scratch, like a sibling's
            if s.scalar(select(Round.id).where(Round.campaign_id == camp.id, Round.checkpoint_id.is_not(None))
                        .limit(1)) is not None:
                return []
            plan = dict(sorted(plan.items())[:1])
    out = []
    for index, (budget, codes) in sorted(plan.items()):
        codes = _frozen_codes(cat, name, index) or codes
        if codes and not model_dir(cat, name, index).exists():
            out.append(Upcoming(name, index, budget, codes))
    return out


def _same_recipe(a: Campaign, b: Campaign) -> bool:
    """Whether two campaigns train their rounds alike (everything but the strategy; warm-started
    ones only their first model, which `upcoming` alone offers)."""
    return ((a.preset, a.steps, a.seed, a.warm_start, a.settings or {})
            == (b.preset, b.steps, b.seed, b.warm_start, b.settings or {}))


def sibling_rounds(cat: Catalog, up: Upcoming, siblings: list[str]) -> list[SiblingRound]:
    """The siblings' rounds at `up`'s index and budget that train on `up.codes` with the same recipe."""
    now = datetime.now(timezone.utc)
    found = []
    with cat.session() as s:
        camp = s.scalar(select(Campaign).where(Campaign.name == up.campaign))
        for name in siblings:
            sib = s.scalar(select(Campaign).where(Campaign.name == name))
            if sib is None or not _same_recipe(camp, sib):
                continue
            rnd = s.scalar(select(Round).where(Round.campaign_id == sib.id, Round.index == up.index))
            if rnd is None or rnd.budget != up.budget:
                continue
            ck = s.get(Checkpoint, rnd.checkpoint_id) if rnd.checkpoint_id is not None else None
            leased = sib.lease_holder is not None and sib.lease_expires_at is not None \
                and sib.lease_expires_at > now
            found.append(SiblingRound(name, rnd.state, run_folder(cat, ck.path) if ck else None, leased))
    return [r for r in found if _frozen_codes(cat, r.campaign, up.index) == up.codes]


def _usable(run: Path | None) -> bool:
    """Whether `run` is a run directory with a readable checkpoint."""
    try:
        return run is not None and run.is_dir() and find_checkpoint(run) is not None
    except BadCheckpoint:
        return False


def _sibling_state(cat: Catalog, up: Upcoming, siblings: list[str]) -> tuple[Path | None, bool]:
    """One reading of the siblings' rounds of `up`'s training: the run directory of a finished
    model of it (or None), and whether another process is training it right now (a round in
    training with no model yet, its campaign leased).  Both from the same reading, so that a
    sibling finishing meanwhile is seen as one or the other, never as neither."""
    rounds = sibling_rounds(cat, up, siblings)
    finished = next((r.model for r in rounds if _usable(r.model)), None)
    return finished, any(r.state == "training" and r.model is None and r.leased for r in rounds)


def trained_by_sibling(cat: Catalog, up: Upcoming, siblings: list[str]) -> Path | None:
    """The run directory of a sibling's finished model of the very same training, if there is one."""
    return _sibling_state(cat, up, siblings)[0]


def wait_for_sibling(cat: Catalog, up: Upcoming, siblings: list[str], *, poll: float | None = None) -> Path | None:
    """A sibling's model of the same training, waiting while another process trains it.

    None as soon as no sibling has it and none is training it (then the campaign trains its own).
    """
    while True:
        source, training = _sibling_state(cat, up, siblings)
        if source is not None or not training:
            return source
        time.sleep(POLL_S if poll is None else poll)


def being_trained(cat: Catalog, name: str, siblings: list[str]) -> bool:
    """Whether another process is training, for a sibling, the model the campaign trains next."""
    plan = upcoming(cat, name, siblings)
    if not plan:
        return False
    source, training = _sibling_state(cat, plan[0], siblings)
    return source is None and training


def reuse(cat: Catalog, name: str, siblings: list[str], *, wait: bool = False, log=lambda _: None) -> int:
    """Adopt every sibling's model of a training the campaign would otherwise do; how many.

    `wait`: while another process trains the campaign's next model for a sibling, wait for it.
    """
    done = 0
    for i, up in enumerate(upcoming(cat, name, siblings)):
        source = wait_for_sibling(cat, up, siblings) if wait and i == 0 else trained_by_sibling(cat, up, siblings)
        if source is not None and adopt(cat, up, source, siblings, log=log):
            done += 1
    return done


def _link_or_copy(src: str, dst: str) -> None:
    """Hard-link a checkpoint file (`checkpoints/step-*/…`, immutable once written); copy the rest."""
    if Path(src).parent.parent.name == CHECKPOINTS:
        try:
            os.link(src, dst)
            return
        except OSError:
            pass
    shutil.copy2(src, dst)


def _staged_copy(source: Path, dest: Path) -> Path:
    """A copy of run `source` in a temp folder beside `dest` (and temp folders of killed copies removed)."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    for stale in dest.parent.glob(f".{dest.name}.*.tmp"):
        shutil.rmtree(stale, ignore_errors=True)
    tmp = stage_dir(dest)
    try:
        shutil.copytree(source, tmp, dirs_exist_ok=True, copy_function=_link_or_copy)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return tmp


def adopt(cat: Catalog, up: Upcoming, source: Path, siblings: list[str], *, log=lambda _: None) -> bool:
    """Put a copy of `source` where `up`'s round trains, under the campaign's lease.

    False (nothing done) when another process holds the campaign or its next training
    changed meanwhile.
    """
    try:
        with leases.acquire(cat, up.campaign) as lease:
            if up not in upcoming(cat, up.campaign, siblings):
                return False
            dest = model_dir(cat, up.campaign, up.index)
            tmp = _staged_copy(source, dest)
            with cat.transaction(actor="experiment") as tx:
                lease.fence(tx.session)
                tx.event(REUSED, f"{up.campaign}/{up.index}", source=str(source), budget=up.budget,
                         n_train=len(up.codes))
                publish_dir(tmp, dest)
    except leases.CampaignBusy:
        return False
    log(f"{up.campaign}: round {up.index} reuses the model trained at {source} "
        f"(same seed, same {len(up.codes)} materials)")
    return True


def reused(cat: Catalog, campaigns: list[str]) -> list[dict[str, str | int]]:
    """Every model reuse recorded for `campaigns`: campaign, round and the run it was copied from."""
    wanted = set(campaigns)
    out = []
    with cat.session() as s:
        for ev in s.scalars(select(Event).where(Event.kind == REUSED).order_by(Event.id)):
            name, _, index = ev.subject.rpartition("/")
            if name in wanted and index.isdigit():
                out.append({"campaign": name, "round": int(index), "source": (ev.details or {}).get("source")})
    return out
