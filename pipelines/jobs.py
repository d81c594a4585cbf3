"""The work of one round, step by step; every step can be killed and run again.

- `train`: trains on the round's training set (frozen in `data/train.json` at the first try)
  in segments of `ckpt_every` steps, each resuming from the run's last checkpoint; then one
  transaction adds the Checkpoint row.  A run directory whose checkpoint is corrupt is moved
  aside (never deleted) and the model is trained again from scratch.
- `evaluate`: test-split metrics, the pool's embedding map and the training curve; one
  transaction writes Round.metrics and moves the round to scoring.
- `score`: σ of every unlabelled pool scan, committed `score_batch` scans at a time; scans
  already scored for the round are skipped.
- `pick` / `cold_start`: the picks, their thumbnails, and one transaction with every
  Selection row and the move to awaiting_labels.

A model that turns out missing or corrupt after training (BadCheckpoint while scoring or
evaluating) sends the round back to training: its derived rows (scores, metrics) are dropped
in one transaction and the model is retrained.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import delete, select

from catalog.db import Catalog
from catalog.models import Campaign, Checkpoint, Family, Material, Measurement, Round, Scan, Score, Selection
from pipelines.campaigns import Pool, pool, target_count
from pipelines.lease import Lease
from pipelines.workspace import (link_measurement, link_scan, model_dir, npy_bytes, round_dir, shrink, thumb_path,
                                 thumbnail)
from umat_al.errors import BadCheckpoint, RunConflict, UmatError
from umat_al.strategies import Candidate, Pick, get_strategy, stratified_random

#: Settings a campaign may override (Campaign.settings), with their defaults.
DEFAULTS: dict[str, Any] = {"samples": 16, "score_pixels": 4096, "tile": 256, "overlap": 32, "score_batch": 8, "thumb_side": 128,
                            "map_side": 128, "train": {}}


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
        return (camp.settings or {}).get(key, DEFAULTS[key])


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


# --- measuring a model -------------------------------------------------------------------------

@dataclass(frozen=True)
class Uncertainty:
    sigma_brdf: float
    sigma_normals: float
    sigma_rough: float
    sigma_spec: float
    sigma_map: np.ndarray  # (h,w), shrunk for display


def _predict(model, scan_path: Path, *, samples: int, tile: int, overlap: int, seed: int, pixels: int = 0):
    """Maps and σ of one scan.  A scan that fits one tile, with `pixels` > 0, gets its σ from a
    fixed-seed stratified subset of that many pixels (umat_al.uncertainty, `pixels=`): the
    ranking scalar at ~1.1-1.3x the cost of one forward instead of ~10x (bench/bench_uncertainty.py),
    and σ maps at the subset grid's resolution, enough for thumbnails.  Larger scans are tiled."""
    import torch

    from umat_al import io as images
    from umat_al.infer import TiledPrediction, predict_tiled
    from umat_al.uncertainty import mc_predict

    scan = images.read_scan(scan_path)
    h, w = scan.size
    if samples and pixels and max(h, w) <= tile and pixels < h * w:
        mc = mc_predict(model, torch.from_numpy(scan.rgb), samples=samples, seed=seed, pixels=pixels)
        sig = {k: np.asarray(v, np.float32)[None] for k, v in mc.sigma_maps.items() if not k.endswith("_mean")}
        return scan, TiledPrediction(maps=np.asarray(mc.prediction, np.float32), sigma=sig,
                                     sigma_brdf_map=np.asarray(mc.sigma_brdf_map, np.float32)[None],
                                     sigma_brdf=float(mc.sigma_brdf),
                                     sigma_means={k: float(v.mean()) for k, v in sig.items()},
                                     timings=dict(mc.timings))
    return scan, predict_tiled(model, scan.rgb, tile=tile, overlap=min(overlap, tile // 4), samples=samples,
                               seed=seed)


def _store_value(x: float | None) -> float:
    """Scores are NOT NULL: a non-finite σ is stored as −inf (ranked last by every strategy)."""
    return float(x) if x is not None and np.isfinite(x) else float("-inf")


def uncertainty(model, scan_path: Path, *, samples: int, tile: int, overlap: int, seed: int,
                map_side: int, pixels: int = 0) -> Uncertainty:
    """σ_BRDF, the per-map mean σ and the σ_BRDF pixel map of one scan (MC Dropout)."""
    _, pred = _predict(model, scan_path, samples=samples, tile=tile, overlap=overlap, seed=seed, pixels=pixels)
    means = pred.sigma_means or {}
    per = {key: next((v for k, v in means.items() if k.startswith(prefix)), None)
           for key, prefix in (("n", "norm"), ("r", "rough"), ("s", "spec"))}
    return Uncertainty(_store_value(pred.sigma_brdf), _store_value(per["n"]), _store_value(per["r"]),
                       _store_value(per["s"]), shrink(np.asarray(pred.sigma_brdf_map, np.float32), map_side)[0])


def finite(obj: Any) -> Any:
    """JSON-safe: non-finite floats become None, numpy scalars become Python numbers."""
    if isinstance(obj, dict):
        return {k: finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite(v) for v in obj]
    if isinstance(obj, (np.floating, float)):
        return float(obj) if np.isfinite(obj) else None
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _pca2(x: np.ndarray) -> np.ndarray:
    """(N,D) -> (N,2) principal coordinates, signs fixed (largest loading positive)."""
    if len(x) < 2:
        return np.zeros((len(x), 2))
    x = x - x.mean(axis=0)
    _, _, vt = np.linalg.svd(x, full_matrices=False)
    vt = vt[:2] * np.sign(vt[:2, [np.argmax(np.abs(v)) for v in vt[:2]]].diagonal())[:, None]
    out = x @ vt.T
    return np.pad(out, ((0, 0), (0, 2 - out.shape[1])))


def embedding(model, everyone, *, side: int) -> dict[str, Any]:
    """Generator.embed of every pool and test scan (centre crop of `side`), reduced to 2-D by PCA."""
    import torch

    from umat_al import io as images

    vecs = []
    with torch.inference_mode():
        for _, _, _, path in everyone:
            rgb = images.read_scan(path).rgb
            h, w = rgb.shape[1:]
            t, l = max(0, (h - side) // 2), max(0, (w - side) // 2)
            crop = torch.from_numpy(np.ascontiguousarray(rgb[:, t:t + side, l:l + side]))[None]
            vecs.append(model.embed(crop)[0].double().numpy())
    xy = _pca2(np.stack(vecs)) if vecs else np.zeros((0, 2))
    return {"method": "pca", "points": [{"code": c, "family": f, "x": float(x), "y": float(y), "picked": False,
                                         "split": split} for (c, f, split, _), (x, y) in zip(everyone, xy)]}


#: Round.metrics names (contract) of metrics.table2's keys.
TABLE2_NAMES = {"l_brdf": "l_brdf", "angular_deg": "angular_deg", "l1_roughness": "rough_l1",
                "rho_roughness": "rough_rho", "l1_specular": "spec_l1", "rho_specular": "spec_rho"}


def test_metrics(model, test, everyone, *, samples: int, tile: int, overlap: int, seed: int,
                 pixels: int = 0) -> dict[str, Any]:
    """Table-2 metrics, L_BRDF, artifact rate and Pearson(σ_BRDF, L_BRDF) over the test split."""
    import torch

    from umat_al import io as images
    from umat_al import metrics as M

    rows, flags = [], []
    for code, family, scan_path, maps_path in test:
        scan, pred = _predict(model, scan_path, samples=samples, tile=tile, overlap=overlap, seed=seed,
                              pixels=pixels)
        gt = torch.from_numpy(images.read_maps(maps_path).to_array())
        est = torch.from_numpy(np.ascontiguousarray(pred.maps, dtype=np.float32))
        t2 = M.table2(gt, est)
        flags.append(bool(M.artifacts(torch.from_numpy(scan.rgb), est, ppi=scan.ppi)["artifact"]))
        rows.append({"code": code, "family": family, **{TABLE2_NAMES[k]: v for k, v in t2.items()},
                     "sigma_brdf": pred.sigma_brdf})
    summary: dict[str, Any] = {k: float(np.nanmean([r[k] for r in rows])) if rows else None
                               for k in TABLE2_NAMES.values()}
    summary["artifact_rate"] = float(np.mean(flags)) if flags else None
    summary["pearson_sigma_lbrdf"] = (M.pearson(torch.tensor([r["sigma_brdf"] for r in rows]),
                                                torch.tensor([r["l_brdf"] for r in rows]))
                                      if len(rows) >= 2 else None)
    per = [{k: r.get(k) for k in ("code", "family", "l_brdf", "angular_deg", "rough_l1", "spec_l1", "sigma_brdf")}
           for r in rows]
    return {"test": summary, "per_material": per, "embedding": embedding(model, everyone, side=tile)}


def train_curve(run: Path) -> list[dict[str, float]]:
    """The training losses the trainer logged (history.json), one row per log interval."""
    try:
        return list(json.loads((run / "history.json").read_text()).get("train", []))
    except (OSError, ValueError):
        return []


# --- training ----------------------------------------------------------------------------------

def _train_set(step: Step, camp: Campaign, folder: Path) -> list[tuple[Path, Path]]:
    """The (scan, maps) links of the round's training set, fixed at the round's first try."""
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
    pairs = [(link_scan(step.cat, sc, m.code, folder), link_measurement(step.cat, me, m.code, folder))
             for m, _, sc, me in rows]
    if not frozen.is_file():
        from umat_al.checkpoint import write_json_atomic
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


def _warm_start(step: Step, camp: Campaign, run: Path, pairs, config) -> int:
    """Seed `run` with the previous training round's last checkpoint; the steps it starts from."""
    from umat_al import checkpoint, train as trainer

    with step.cat.session() as s:
        prev = s.scalar(select(Checkpoint).join(Round, Checkpoint.id == Round.checkpoint_id)
                        .where(Round.campaign_id == camp.id, Round.index < step.index)
                        .order_by(Round.index.desc()).limit(1))
    if prev is None or run.exists():
        return 0
    ckpt = checkpoint.require(prev.path)
    (run / checkpoint.CHECKPOINTS).mkdir(parents=True)
    shutil.copytree(ckpt.path, run / checkpoint.CHECKPOINTS / ckpt.path.name)
    (run / checkpoint.CHECKPOINTS / checkpoint.LATEST).write_text(ckpt.path.name)
    pairs = trainer._as_pairs(pairs)
    record = {"train": replace(config, steps=ckpt.step + camp.steps).as_dict(),
              "data": {"train": trainer._describe(pairs), "val": []}}
    checkpoint.write_json_atomic(run / "config.json", record)
    step.log(f"warm start from {prev.path} (step {ckpt.step})")
    return ckpt.step


def train(step: Step) -> str:
    """Train (or resume) the round's model; commit its Checkpoint row."""
    from umat_al import checkpoint
    from umat_al.train import TrainConfig
    from umat_al.train import train as run_training

    camp, rnd = _load(step)
    folder, run = round_dir(step.cat, camp.name, rnd.index) / "data", model_dir(step.cat, camp.name, rnd.index)
    pairs = _train_set(step, camp, folder)
    try:
        config = TrainConfig(**{"preset": camp.preset, "steps": camp.steps, "seed": camp.seed,
                                "ckpt_every": min(500, camp.steps), **step.setting(camp, "train")})
    except TypeError as e:
        raise UmatError(f"campaign {camp.name}: bad training setting ({e})") from None
    t0 = time.perf_counter()
    start = _warm_start(step, camp, run, pairs, config) if camp.warm_start else 0
    total = start + camp.steps if camp.warm_start else config.steps
    for attempt in (1, 2):
        try:
            ckpt = checkpoint.find(run) if run.exists() else None
            done = ckpt.step if ckpt else 0
            if done:
                step.log(f"round {rnd.index}: resuming training from step {done} of {total}")
            while True:
                target = min(total, done + config.ckpt_every)
                result = run_training(pairs, run, replace(config, steps=target), resume=True,
                                      progress=step.progress)
                done = result.step
                step.lease.renew()  # LeaseLost here if another process took the campaign over
                if done >= total:
                    break
                pause("train")
            break
        except (BadCheckpoint, RunConflict) as e:
            if attempt == 2:
                raise
            _move_aside(run, str(e), step)
            if camp.warm_start:
                _warm_start(step, camp, run, pairs, config)
    model = checkpoint.load_generator(run)
    ident = model.checkpoint
    with step.cat.transaction(actor=step.actor) as tx:
        step.lease.fence(tx.session)
        r = tx.session.get(Round, rnd.id)
        ck = Checkpoint(campaign_id=camp.id, round_id=r.id, path=str(run.resolve()),
                        sha256=ident["generator_sha256"], preset=camp.preset, step=ident["step"],
                        config={"train": config.as_dict(), "n_train": len(pairs), "warm_start": camp.warm_start,
                                "checkpoint": ident["checkpoint"]})
        tx.session.add(ck)
        tx.session.flush()
        r.checkpoint_id = ck.id
        r.timings = _timings(r, train_s=time.perf_counter() - t0)
        tx.event("round.trained", f"{camp.name}/{r.index}", checkpoint=ck.path, step=ck.step, n_train=len(pairs))
    return f"round {rnd.index}: trained on {len(pairs)} materials to step {ident['step']}"


def load_model(step: Step, rnd: Round):
    """The round's trained generator, checked against the Checkpoint row's hash (BadCheckpoint)."""
    from umat_al import checkpoint

    with step.cat.session() as s:
        ck = s.get(Checkpoint, rnd.checkpoint_id)
    model = checkpoint.load_generator(ck.path)
    if ck.sha256 and model.checkpoint["generator_sha256"] != ck.sha256:
        raise BadCheckpoint(f"{ck.path}: generator weights differ from the ones round {rnd.index} "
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
    """Round.metrics on the test split (+ embedding map, training curve); state -> scoring."""
    camp, rnd = _load(step)
    try:
        model = load_model(step, rnd)
    except BadCheckpoint as e:
        return retrain(step, rnd, e)
    t0 = time.perf_counter()
    folder = round_dir(step.cat, camp.name, rnd.index) / "data"
    with step.cat.session() as s:
        p = pool(s, camp)
        test_ids = set(s.scalars(select(Material.id).where(Material.split == "test",
                                                           Material.id.in_(select(Scan.material_id)))))
        test = [(m.code, fam, link_scan(step.cat, sc, m.code, folder), link_measurement(step.cat, me, m.code, folder))
                for m, fam, sc, me in _rows(s, test_ids) if me is not None]
        everyone = [(m.code, fam, m.split, link_scan(step.cat, sc, m.code, folder))
                    for m, fam, sc, _ in _rows(s, test_ids | set(p.family))]
        ck = s.get(Checkpoint, rnd.checkpoint_id)
    n_train = len(json.loads((folder / "train.json").read_text())["codes"])
    metrics = test_metrics(model, test, everyone, samples=step.setting(camp, "samples"),
                           tile=step.setting(camp, "tile"), overlap=step.setting(camp, "overlap"), seed=camp.seed,
                           pixels=step.setting(camp, "score_pixels"))  # σ_BRDF scalar for ρ(σ, L_BRDF)
    metrics = {"n_train": n_train, "budget": rnd.budget, **metrics,
               "train_curve": train_curve(Path(ck.path)),
               "model": {"preset": ck.preset, "params": sum(w.numel() for w in model.parameters()),
                         "checkpoint": ck.path, "sha256": ck.sha256, "steps": ck.step}}
    with step.cat.transaction(actor=step.actor) as tx:
        step.lease.fence(tx.session)
        r = tx.session.get(Round, rnd.id)
        r.metrics = finite(metrics)
        r.timings = _timings(r, evaluate_s=time.perf_counter() - t0)
        r.state = "scoring"
        tx.event("round.state", f"{camp.name}/{r.index}", state="scoring",
                 l_brdf=metrics["test"].get("l_brdf"), n_test=len(test))
    lb = metrics["test"].get("l_brdf")
    return (f"round {rnd.index}: evaluated on {len(test)} test materials"
            + (f" (L_BRDF {lb:.4g})" if isinstance(lb, float) else ""))


# --- scoring -----------------------------------------------------------------------------------

def score(step: Step, *, final: bool) -> str:
    """σ of every unlabelled pool scan not yet scored for the round, in committed batches."""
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
                                         sigma_normals=u.sigma_normals, sigma_rough=u.sigma_rough,
                                         sigma_spec=u.sigma_spec, map_sha256=tx.put_bytes(npy_bytes(u.sigma_map))))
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


# --- selecting ---------------------------------------------------------------------------------

def _candidates(s, rnd: Round, p: Pool) -> tuple[list[Candidate], dict[str, Score]]:
    """Each pickable material with its highest-σ_BRDF score of this round."""
    best: dict[str, Score] = {}
    for sc, code in s.execute(select(Score, Material.code).join(Scan, Score.scan_id == Scan.id)
                              .join(Material, Scan.material_id == Material.id)
                              .where(Score.round_id == rnd.id, Material.id.in_(list(p.candidates())))):
        if code not in best or sc.sigma_brdf > best[code].sigma_brdf:
            best[code] = sc
    fam = {p.code[mid]: p.family[mid] for mid in p.candidates()}
    nan = float("nan")
    table = [Candidate(code, fam[code], *((best[code].sigma_brdf, best[code].sigma_normals, best[code].sigma_rough,
                                           best[code].sigma_spec) if code in best else (nan, nan, nan, nan)))
             for code in sorted(fam)]
    return table, best


def _thumbnails(step: Step, camp: Campaign, rnd: Round, picks: list[Pick], maps: dict[str, str | None]) -> None:
    """thumbs/{code}.png of every pick: its scan, and its σ_BRDF map where it was scored."""
    folder = round_dir(step.cat, camp.name, rnd.index) / "data"
    with step.cat.session() as s:
        scans = {m.code: m.scans[0] for m in s.scalars(select(Material).where(
            Material.code.in_([p.code for p in picks])))}
    for chosen in picks:
        sha = maps.get(chosen.code)
        thumbnail(thumb_path(step.cat, camp.name, rnd.index, chosen.code),
                  link_scan(step.cat, scans[chosen.code], chosen.code, folder),
                  step.cat.store.read(sha) if sha else None, side=step.setting(camp, "thumb_side"))


def _commit_picks(step: Step, rnd: Round, picks: list[Pick], t0: float, what: str) -> str:
    with step.cat.transaction(actor=step.actor) as tx:
        step.lease.fence(tx.session)
        s = tx.session
        ids = dict(s.execute(select(Material.code, Material.id).where(Material.code.in_([p.code for p in picks]))).all())
        for p in picks:
            s.add(Selection(round_id=rnd.id, material_id=ids[p.code], rank=p.rank,
                            score=_store_value(p.score), reason=p.reason))
        r = s.get(Round, rnd.id)
        if r.metrics and "embedding" in r.metrics:
            picked = {p.code for p in picks}
            points = [{**pt, "picked": pt["code"] in picked} for pt in r.metrics["embedding"]["points"]]
            r.metrics = {**r.metrics, "embedding": {**r.metrics["embedding"], "points": points}}
        r.timings = _timings(r, select_s=time.perf_counter() - t0)
        r.state = "awaiting_labels"
        tx.event("round.select", f"{step.campaign}/{r.index}", strategy=r.strategy, requested=[p.code for p in picks])
    return f"round {rnd.index}: requested {len(picks)} materials ({what})"


def _k(p: Pool, budget: float) -> int:
    return max(0, min(target_count(budget, p.size) - len(p.labeled), len(p.candidates())))


def pick(step: Step, *, budget: float) -> str:
    """Pick enough materials to reach `budget` by the round's strategy; one transaction."""
    camp, rnd = _load(step)
    t0 = time.perf_counter()
    with step.cat.session() as s:
        if s.scalar(select(Selection.id).where(Selection.round_id == rnd.id).limit(1)) is not None:
            raise UmatError(f"round {rnd.index} already has selections but is still 'selecting'")
        p = pool(s, camp)
        table, best = _candidates(s, rnd, p)
    picks = get_strategy(rnd.strategy, seed=camp.seed + rnd.index).select(table, _k(p, budget))
    _thumbnails(step, camp, rnd, picks, {code: sc.map_sha256 for code, sc in best.items()})
    return _commit_picks(step, rnd, picks, t0, f"{rnd.strategy}, to reach {budget:g}%")


def cold_start(step: Step, *, budget: float) -> str:
    """The first request of a campaign with too few labels: seeded random, stratified by family."""
    camp, rnd = _load(step)
    t0 = time.perf_counter()
    with step.cat.session() as s:
        p = pool(s, camp)
        cands = sorted(p.candidates(), key=lambda mid: p.code[mid])
    table = [Candidate(p.code[mid], p.family[mid], 0.0, 0.0, 0.0, 0.0) for mid in cands]
    sizes: dict[str, int] = {}
    for fam in p.family.values():
        sizes[fam] = sizes.get(fam, 0) + 1
    picks = stratified_random(table, _k(p, budget), seed=camp.seed, have=p.labeled_by_family(), sizes=sizes)
    _thumbnails(step, camp, rnd, picks, {})
    return _commit_picks(step, rnd, picks, t0, f"cold start to reach {budget:g}%")
