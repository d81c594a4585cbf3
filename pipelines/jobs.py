"""The work of one round, step by step; every step can be killed and run again.

- `train`: trains on the round's training set (frozen in `data/train.json` at the first try)
  in segments of `ckpt_every` steps, each resuming from the run's last checkpoint; then one
  transaction adds the Checkpoint row.  A run directory whose checkpoint is corrupt is moved
  aside (never deleted) and the model is trained again from scratch.
- `evaluate`: test-split metrics, the pool's embedding map and the training curve; one
  transaction writes Round.metrics and moves the round to scoring.
- `score`: σ (and the embedding) of every unlabelled pool scan, committed `score_batch` scans
  at a time; scans already scored for the round are skipped.
- `pick` (`pipelines.selecting`): the picks (the cold start's too), their thumbnails, and one
  transaction with every Selection row and the move to awaiting_labels.

A model that turns out missing or corrupt after training (BadCheckpoint while scoring or
evaluating) sends the round back to training: its derived rows (scores, metrics) are dropped
in one transaction and the model is retrained.

What a trained model is measured with (σ of a scan, the test metrics, the embedding map) is
`pipelines.evaluation`; this module does the catalog side of each step.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from sqlalchemy import delete, select

from catalog.db import Catalog
from catalog.models import Campaign, Checkpoint, Family, Material, Measurement, Round, Scan, Score
from pipelines.campaigns import pool
from pipelines.evaluation import calibrate, pool_means, test_metrics, uncertainty
from pipelines.formatting import json_safe, trained_on
from pipelines.lease import Lease
from pipelines.map_columns import score_columns, score_sigmas
from pipelines.recipe import maps_tiles, round_training, setting
from pipelines.round_metrics import headline, train_curve, trivial_warning, untested_warning
from pipelines.workspace import (link_measurement, link_scan, model_dir, npy_bytes, round_dir, run_folder,
                                 stored_run)
from umat_al import checkpoint
from umat_al.checkpoint import CALIBRATION, write_json_atomic
from umat_al.data import Pair
from umat_al.errors import BadCheckpoint, RunConflict, UmatError
from umat_al.train import train as run_training

class NothingToTrain(UmatError):
    """A round needs a model, but the campaign has no labelled pool material to train it on."""


@dataclass
class Step:
    """What a job needs: the catalog, the lease it works under, and which round."""

    cat: Catalog
    lease: Lease
    campaign: str
    campaign_id: int
    round_id: int
    index: int
    actor: str
    log: Callable[[str], None]
    progress: bool = False

    def setting(self, camp: Campaign, key: str) -> Any:
        return setting(camp, key)


def test_split(cat: Catalog, s, folder: Path) -> tuple[set[int], list[tuple[str, str, Path, Path]]]:
    """(ids of the test materials with a scan, not retired; (code, family, scan, maps) of those measured),
    linked in `folder`."""
    ids = set(s.scalars(select(Material.id).where(Material.split == "test", Material.retired_at.is_(None),
                                                  Material.id.in_(select(Scan.material_id)))))
    return ids, [(m.code, fam, link_scan(cat, sc, m.code, folder), link_measurement(cat, me, m.code, folder))
                 for m, fam, sc, me in _rows(s, ids) if me is not None]


def pause(point: str) -> None:
    """Sleep at a named point if UMAT_AL_PAUSE says so ("train:30,score:5"): for fault tests."""
    for item in filter(None, os.environ.get("UMAT_AL_PAUSE", "").split(",")):
        name, _, seconds = item.partition(":")
        if name == point:
            time.sleep(float(seconds or 60))


def _load(step: Step) -> tuple[Campaign, Round]:
    with step.cat.session() as s:
        return s.get(Campaign, step.campaign_id), s.get(Round, step.round_id)


def _rows(s, ids) -> list[tuple[Material, str, Scan, Measurement | None]]:
    """(material, family, first scan, first measurement) per material id, in code order."""
    out = []
    for m, fam in s.execute(select(Material, Family.name).join(Family).where(Material.id.in_(list(ids)))
                            .order_by(Material.code)):
        out.append((m, fam, m.scans[0], m.measurements[0] if m.measurements else None))
    return out


def _timings(rnd: Round, **values: float) -> dict[str, float]:
    return {**(rnd.timings or {}), **{k: round(v, 3) for k, v in values.items()}}


# --- training ----------------------------------------------------------------------------------

def _train_set(step: Step, camp: Campaign, folder: Path) -> list:
    """The round's measured materials (umat_al.data.Pair of links), fixed at the round's first try."""
    frozen = folder / "train.json"
    with step.cat.session() as s:
        if frozen.is_file():
            codes = json.loads(frozen.read_text())["codes"]
            ids = set(s.scalars(select(Material.id).where(Material.code.in_(codes))))
        else:
            p = pool(s, camp)
            ids = p.labeled
            if not p.size:
                raise NothingToTrain(f"campaign {camp.name} round {step.index}: the pool is empty; import scans "
                                     f"first (`umat-al import scans`)")
            if not ids:
                raise NothingToTrain(
                    f"campaign {camp.name} round {step.index}: no measured pool material to train on "
                    f"(0 of {p.size} labelled); import measurements (`umat-al import measurements`) "
                    f"or measure the requested ones (`umat-al next`)")
        rows = _rows(s, ids)
    pairs = [Pair(m.code, fam, link_scan(step.cat, sc, m.code, folder), link_measurement(step.cat, me, m.code, folder))
             for m, fam, sc, me in rows]
    if not frozen.is_file():
        write_json_atomic(frozen, {"codes": [m.code for m, *_ in rows]})
    return pairs


def _move_aside(path: Path, why: str, step: Step) -> Path | None:
    """Rename a broken run directory to `model.bad-<time>` (nothing is deleted)."""
    if not path.exists():
        return None
    dest = path.with_name(f"{path.name}.bad-{datetime.now(timezone.utc):%Y%m%dT%H%M%S%f}")
    os.replace(path, dest)
    step.log(f"{path}: {why}; moved to {dest.name}, training again from scratch")
    return dest


def _previous_checkpoint(step: Step, camp: Campaign) -> Checkpoint | None:
    """The previous trained round's Checkpoint row: where a warm-started round begins."""
    with step.cat.session() as s:
        return s.scalar(select(Checkpoint).join(Round, Checkpoint.id == Round.checkpoint_id)
                        .where(Round.campaign_id == camp.id, Round.index < step.index)
                        .order_by(Round.index.desc()).limit(1))


def _fitted_codes(step: Step, prev: Checkpoint | None) -> set[str] | None:
    """The codes the model of Checkpoint `prev` was fitted on (its run's heldout.json), None without one."""
    if prev is None:
        return None
    path = run_folder(step.cat, prev.path) / checkpoint.HELDOUT
    try:
        return set(json.loads(path.read_text())["train"])
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise BadCheckpoint(f"{path}: cannot read the materials the previous round's model was fitted on "
                            f"({e}); a warm-started round needs them for its budget") from None


def train(step: Step) -> str:
    """Train (or resume) the round's model; commit its Checkpoint row."""
    camp, rnd = _load(step)
    folder, run = round_dir(step.cat, camp.name, rnd.index) / "data", model_dir(step.cat, camp.name, rnd.index)
    pairs = _train_set(step, camp, folder)
    prev = _previous_checkpoint(step, camp) if camp.warm_start else None
    fit, val, config = round_training(camp, pairs, warm_from=_fitted_codes(step, prev))
    t0 = time.perf_counter()
    if prev is not None and not run.exists():
        step.log(f"round {rnd.index}: warm start from the weights of {run_folder(step.cat, prev.path)}")
    for attempt in (1, 2):
        try:
            ckpt = checkpoint.find(run) if run.exists() else None
            done = ckpt.step if ckpt else 0
            if done:
                step.log(f"round {rnd.index}: resuming training from step {done} of {config.steps}")
            while True:
                result = run_training(fit, run, config, val_pairs=val, resume=True, progress=step.progress,
                                      init_weights=run_folder(step.cat, prev.path) if prev else None,
                                      until=done + config.ckpt_every,
                                      split={"validation": "recipe.validation_split", "fraction":
                                             setting(camp, "val_fraction"), "min": setting(camp, "val_min")})
                done = result.step
                step.lease.renew()  # LeaseLost here if another process took the campaign over
                if result.finished:
                    break
                pause("train")
            break
        except (BadCheckpoint, RunConflict) as e:
            if attempt == 2:
                raise
            _move_aside(run, str(e), step)
    model = checkpoint.load_generator(run)
    ident = model.checkpoint
    with step.cat.transaction(actor=step.actor) as tx:
        step.lease.fence(tx.session)
        r = tx.session.get(Round, rnd.id)
        ck = Checkpoint(campaign_id=camp.id, round_id=r.id, path=stored_run(step.cat, run),
                        sha256=ident["generator_sha256"], preset=camp.preset, step=ident["step"],
                        config={"train": config.as_dict(), "n_train": len(pairs), "n_fit": len(fit),
                                "validation": [p.code for p in val], "best": result.best,
                                "stopped_early": result.stopped, "steps_done": result.step,
                                "warm_start": camp.warm_start, "init_weights": prev.path if prev else None,
                                "checkpoint": ident["checkpoint"]})
        tx.session.add(ck)
        tx.session.flush()
        r.checkpoint_id = ck.id
        r.timings = _timings(r, train_s=time.perf_counter() - t0)
        tx.event("round.trained", f"{camp.name}/{r.index}", checkpoint=ck.path, step=ck.step, n_train=len(pairs))
    return f"round {rnd.index}: {trained_on(len(pairs), len(val), chose=config.select_best)} for {result.step} of {config.steps} steps" + (
        f", best at step {ident['step']}" if val and config.select_best else "") + "".join(
        f"\n{line}" for line in result.warnings)



def load_model(step: Step, rnd: Round):
    """The round's trained generator, checked against the Checkpoint row's hash (BadCheckpoint)."""
    with step.cat.session() as s:
        ck = s.get(Checkpoint, rnd.checkpoint_id)
    run = run_folder(step.cat, ck.path)
    model = checkpoint.load_generator(run)
    if ck.sha256 and model.checkpoint["generator_sha256"] != ck.sha256:
        raise BadCheckpoint(f"{run}: generator weights differ from the ones round {rnd.index} "
                            f"was trained to (sha256 {ck.sha256[:12]}…)")
    return model


def retrain(step: Step, rnd: Round, error: BadCheckpoint) -> str:
    """Send the round back to training: move the model aside, drop its scores and metrics."""
    run = model_dir(step.cat, step.campaign, rnd.index)
    moved = _move_aside(run, str(error), step)
    with step.cat.transaction(actor=step.actor) as tx:
        step.lease.fence(tx.session)
        s = tx.session
        dropped = s.execute(delete(Score).where(Score.round_id == rnd.id)).rowcount
        r = s.get(Round, rnd.id)
        r.checkpoint_id, r.metrics, r.state = None, None, "training"
        r.timings = {}
        tx.event("round.retrain", f"{step.campaign}/{rnd.index}", error=str(error),
                 moved_to=str(moved) if moved else None, scores_dropped=dropped)
    return f"round {rnd.index}: model unusable ({error}); retraining"


# --- evaluation --------------------------------------------------------------------------------

def evaluate(step: Step) -> str:
    """Round.metrics on the test split beside the trivial predictor's (the training set's mean
    roughness and specular), + embedding map, training curve, and the calibration of σ_BRDF on
    the validation carve-out (also written to the model's folder for `umat-al predict`); state ->
    scoring.  The message ends in a `warning:` line when there was no test material or the model
    does not beat the trivial predictor."""
    camp, rnd = _load(step)
    try:
        model = load_model(step, rnd)
    except BadCheckpoint as e:
        return retrain(step, rnd, e)
    t0 = time.perf_counter()
    folder = round_dir(step.cat, camp.name, rnd.index) / "data"
    codes = json.loads((folder / "train.json").read_text())["codes"]
    with step.cat.session() as s:
        p = pool(s, camp)
        test_ids, test = test_split(step.cat, s, folder)
        everyone = [(m.code, fam, m.split, link_scan(step.cat, sc, m.code, folder))
                    for m, fam, sc, _ in _rows(s, test_ids | set(p.family))]
        trained = [link_measurement(step.cat, me, m.code, folder)
                   for m, _, _, me in _rows(s, set(s.scalars(select(Material.id).where(Material.code.in_(codes)))))
                   if me is not None]
        ck = s.get(Checkpoint, rnd.checkpoint_id)
        val_ids = set(s.scalars(select(Material.id).where(Material.code.in_(ck.config.get("validation", [])))))
        val = [(m.code, fam, link_scan(step.cat, sc, m.code, folder), link_measurement(step.cat, me, m.code, folder))
               for m, fam, sc, me in _rows(s, val_ids) if me is not None]
    how = dict(samples=step.setting(camp, "samples"), tile=step.setting(camp, "tile"),
               overlap=step.setting(camp, "overlap"), seed=camp.seed,
               pixels=step.setting(camp, "score_pixels"),  # σ_BRDF scalar for ρ(σ, L_BRDF)
               maps_tiles=maps_tiles(camp))
    metrics = test_metrics(model, test, everyone, trivial=pool_means(trained), **how)
    metrics["calibration"] = calibrate(model, val, metrics["per_material"], **how)
    run = run_folder(step.cat, ck.path)
    write_json_atomic(run / CALIBRATION, json_safe(metrics["calibration"]))
    metrics = json_safe({"n_train": len(codes), "n_validation": len(val), "budget": rnd.budget,
                        "chose_checkpoint": bool(ck.config.get("train", {}).get("select_best")), **metrics,
                      "train_curve": train_curve(run),
                      "model": {"preset": ck.preset, "params": sum(w.numel() for w in model.parameters()),
                                "checkpoint": ck.path, "sha256": ck.sha256, "steps": ck.step}})
    with step.cat.transaction(actor=step.actor) as tx:
        step.lease.fence(tx.session)
        r = tx.session.get(Round, rnd.id)
        r.metrics = metrics
        r.timings = _timings(r, evaluate_s=time.perf_counter() - t0)
        r.state = "scoring"
        tx.event("round.state", f"{camp.name}/{r.index}", state="scoring",
                 l_brdf=metrics["test"].get("l_brdf"), skill_l_brdf=metrics["test"].get("skill_l_brdf"),
                 n_test=len(test))
    said = headline(metrics["test"])
    warning = (untested_warning(len(test), who=f"round {rnd.index}")
               or trivial_warning(metrics["test"], who=f"round {rnd.index}'s model"))
    return (f"round {rnd.index}: evaluated on {len(test)} test materials" + (f": {said}" if said else "")
            + (f"\n{warning}" if warning else ""))


# --- scoring -----------------------------------------------------------------------------------

#: The campaign settings a scan's σ depends on besides the model and the seed (`uncertainty`'s).
SCORE_SETTINGS = ("samples", "tile", "overlap", "map_side", "score_pixels")


def _scored_elsewhere(step: Step, camp: Campaign, rnd: Round, scan_ids: list[int]) -> tuple[dict[int, Score], list[str]]:
    """({scan id: Score}, "CAMPAIGN/round") of `scan_ids` scored by other rounds with the very same
    model (generator sha256), seed and σ settings: σ is a seeded computation of the model and the
    scan, so those scores are this round's (siblings of an experiment sharing a model score once)."""
    with step.cat.session() as s:
        ck = s.get(Checkpoint, rnd.checkpoint_id) if rnd.checkpoint_id is not None else None
        if ck is None or not ck.sha256 or not scan_ids:
            return {}, []
        mine = (camp.seed, *(setting(camp, k) for k in SCORE_SETTINGS))
        found: dict[int, Score] = {}
        sources = []
        for other, owner in s.execute(select(Round, Campaign).join(Checkpoint, Round.checkpoint_id == Checkpoint.id)
                                      .join(Campaign, Round.campaign_id == Campaign.id)
                                      .where(Checkpoint.sha256 == ck.sha256, Round.id != rnd.id)
                                      .order_by(Round.id)):
            if (owner.seed, *(setting(owner, k) for k in SCORE_SETTINGS)) != mine:
                continue
            rows = [sc for sc in s.scalars(select(Score).where(Score.round_id == other.id,
                                                               Score.scan_id.in_(scan_ids)))
                    if sc.scan_id not in found]
            if rows:
                found.update((sc.scan_id, sc) for sc in rows)
                sources.append(f"{owner.name}/{other.index}")
        s.expunge_all()
    return found, sources


def score(step: Step, *, final: bool) -> str:
    """σ of every unlabelled pool scan not yet scored for the round, in committed batches (copied
    from another round with the very same model and σ settings where it has them)."""
    camp, rnd = _load(step)
    folder = round_dir(step.cat, camp.name, rnd.index) / "data"
    with step.cat.session() as s:
        p = pool(s, camp)
        done = set(s.scalars(select(Score.scan_id).where(Score.round_id == rnd.id)))
        todo = [(sc.id, m.code, link_scan(step.cat, sc, m.code, folder))
                for m in s.scalars(select(Material).where(Material.id.in_(list(p.unlabeled))).order_by(Material.code))
                for sc in m.scans if sc.id not in done]
    scored = 0
    with step.cat.transaction(actor=step.actor) as tx:  # a round with nothing to score says so too
        step.lease.fence(tx.session)
        r = tx.session.get(Round, rnd.id)
        r.timings = _timings(r, score_s=(r.timings or {}).get("score_s", 0.0))
    reused, sources = _scored_elsewhere(step, camp, rnd, [scan_id for scan_id, _, _ in todo])
    if reused:
        with step.cat.transaction(actor=step.actor) as tx:
            step.lease.fence(tx.session)
            tx.session.add_all(Score(round_id=rnd.id, scan_id=sc.scan_id, sigma_brdf=sc.sigma_brdf,
                                     **score_columns(score_sigmas(sc)), map_sha256=sc.map_sha256,
                                     embedding=sc.embedding)
                               for sc in reused.values())
            tx.event("round.scores_reused", f"{camp.name}/{rnd.index}", scores=len(reused), sources=sources)
        scored += len(reused)
        todo = [t for t in todo if t[0] not in reused]
        step.log(f"round {rnd.index}: {len(reused)} scans' scores taken from {', '.join(sources)} "
                 f"(the same model and σ settings)")
    if todo:
        try:
            model = load_model(step, rnd)
        except BadCheckpoint as e:
            return retrain(step, rnd, e)
        batch = max(1, int(step.setting(camp, "score_batch")))
        for i in range(0, len(todo), batch):
            t0 = time.perf_counter()
            rows = [(scan_id, uncertainty(model, path, samples=step.setting(camp, "samples"),
                                          tile=step.setting(camp, "tile"), overlap=step.setting(camp, "overlap"),
                                          seed=camp.seed, map_side=step.setting(camp, "map_side"),
                                          pixels=step.setting(camp, "score_pixels")))
                    for scan_id, _, path in todo[i:i + batch]]
            with step.cat.transaction(actor=step.actor) as tx:
                step.lease.fence(tx.session)
                for scan_id, u in rows:
                    tx.session.add(Score(round_id=rnd.id, scan_id=scan_id, sigma_brdf=u.sigma_brdf,
                                         **score_columns(u.sigma), map_sha256=tx.put_bytes(npy_bytes(u.sigma_map)),
                                         embedding=u.embedding))
                r = tx.session.get(Round, rnd.id)
                r.timings = _timings(r, score_s=(r.timings or {}).get("score_s", 0.0) + time.perf_counter() - t0)
            scored += len(rows)
            step.log(f"round {rnd.index}: scored {len(done) + scored} of {len(done) + len(todo)} scans")
            pause("score")
    state = "done" if final else "selecting"
    with step.cat.transaction(actor=step.actor) as tx:
        step.lease.fence(tx.session)
        r = tx.session.get(Round, rnd.id)
        r.state = state
        if final:
            r.finished_at = datetime.now(timezone.utc)
        tx.event("round.state", f"{camp.name}/{r.index}", state=state, scored=scored)
    return f"round {rnd.index}: scored {scored} scans" + (" (final budget: no selection)" if final else "")
