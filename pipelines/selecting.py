"""The selecting step of a round (`pick`): which materials the lab measures next, and why.

The round's candidates (`_candidates`: each pickable material with its highest-σ_BRDF score of
the round and that scan's embedding; unscored for a cold start) are ranked by the round's
strategy (`umat_al.strategies`), built with the campaign's `strategy_params`; a strategy that
ranks by embeddings gets them (`_embedded`: the round's, or for the typicality cold start an
untrained generator's).  The picks' thumbnails (and, where the round has a model and Mitsuba is
installed, their rendered previews) are written, then one transaction adds every Selection row
and moves the round to awaiting_labels.  Like every step of `pipelines.jobs`, it can be killed
and run again.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from dataclasses import replace

import numpy as np
from sqlalchemy import select

from catalog.models import Campaign, Material, Round, Scan, Score, Selection
from pipelines.campaigns import Pool, pool, target_count
from pipelines.evaluation import untrained_embeddings
from pipelines.jobs import Step, _load, _rows, _timings, load_model
from pipelines.map_columns import score_sigmas
from pipelines.previews import render_previews
from pipelines.recipe import training_config
from pipelines.round_metrics import store_value
from pipelines.workspace import link_measurement, link_scan, preview_path, round_dir, thumb_path, thumbnail
from umat_al.errors import UmatError
from umat_al.strategies import Candidate, Pick, Strategy, get_strategy, strategy_class


def _candidates(s, rnd: Round, p: Pool) -> tuple[list[Candidate], dict[str, Score]]:
    """Each pickable material with its highest-σ_BRDF score of this round (and that scan's embedding)."""
    best: dict[str, Score] = {}
    for sc, code in s.execute(select(Score, Material.code).join(Scan, Score.scan_id == Scan.id)
                              .join(Material, Scan.material_id == Material.id)
                              .where(Score.round_id == rnd.id, Material.id.in_(list(p.candidates())))):
        if code not in best or sc.sigma_brdf > best[code].sigma_brdf:
            best[code] = sc
    fam = {p.code[mid]: p.family[mid] for mid in p.candidates()}
    table = [Candidate(code, fam[code], best[code].sigma_brdf, score_sigmas(best[code]),
                       None if best[code].embedding is None else np.asarray(best[code].embedding, np.float64))
             if code in best else Candidate(code, fam[code]) for code in sorted(fam)]
    return table, best


def _embedded(step: Step, camp: Campaign, rnd: Round, table: list[Candidate],
              strategy: Strategy) -> list[Candidate]:
    """The table a strategy that ranks by embeddings needs: a cold start's candidates embedded by an
    untrained generator (`pipelines.evaluation.untrained_embeddings`); for a trained round, the
    table as scored, with a log line where its scores have no embedding (the strategy falls back)."""
    if strategy.uses_model:
        missing = sum(1 for c in table if c.embedding is None and math.isfinite(c.sigma_brdf))
        if missing:
            step.log(f"campaign {camp.name} round {rnd.index}: {missing} of {len(table)} candidates' scores have no "
                     f"embedding (scored before embeddings were kept, or not finite); {rnd.strategy} falls back "
                     f"to \u03c3_BRDF order")
        return table
    folder = round_dir(step.cat, camp.name, rnd.index) / "data"
    with step.cat.session() as s:
        ids = set(s.scalars(select(Material.id).where(Material.code.in_([c.code for c in table]))))
        scans = {m.code: link_scan(step.cat, sc, m.code, folder) for m, _, sc, _ in _rows(s, ids)}
    vectors = untrained_embeddings(camp.preset, training_config(camp, n_fit=1).generator, seed=camp.seed,
                                   scans=[scans[c.code] for c in table], side=step.setting(camp, "tile"))
    step.log(f"round {rnd.index}: embedded {len(table)} pool scans with an untrained {camp.preset} generator "
             f"(seed {camp.seed}) for the typicality cold start")
    return [replace(c, embedding=v) for c, v in zip(table, vectors)]


def _thumbnails(step: Step, camp: Campaign, rnd: Round, picks: list[Pick], maps: dict[str, str | None]) -> None:
    """thumbs/{code}.png of every pick: its scan, and its σ_BRDF map where it was scored; and
    previews/{code}.png where the round has a model to predict with (pipelines.previews; not the cold start)."""
    folder = round_dir(step.cat, camp.name, rnd.index) / "data"
    with step.cat.session() as s:
        rows = {m.code: (m.scans[0], m.measurements[0] if m.measurements else None) for m in s.scalars(
            select(Material).where(Material.code.in_([p.code for p in picks])))}
    scans = {}
    for chosen in picks:
        sha = maps.get(chosen.code)
        scans[chosen.code] = link_scan(step.cat, rows[chosen.code][0], chosen.code, folder)
        thumbnail(thumb_path(step.cat, camp.name, rnd.index, chosen.code), scans[chosen.code],
                  step.cat.store.read(sha) if sha else None, side=step.setting(camp, "thumb_side"))
    if rnd.checkpoint_id is not None:
        render_previews([(p.code, scans[p.code], None if rows[p.code][1] is None else
                          link_measurement(step.cat, rows[p.code][1], p.code, folder),
                          preview_path(step.cat, camp.name, rnd.index, p.code)) for p in picks],
                        load_model=lambda: load_model(step, rnd), tile=step.setting(camp, "tile"),
                        overlap=step.setting(camp, "overlap"), log=step.log, who=f"round {rnd.index}")


def _commit_picks(step: Step, rnd: Round, picks: list[Pick], t0: float, what: str) -> str:
    with step.cat.transaction(actor=step.actor) as tx:
        step.lease.fence(tx.session)
        s = tx.session
        ids = dict(s.execute(select(Material.code, Material.id).where(Material.code.in_([p.code for p in picks]))).all())
        for p in picks:
            s.add(Selection(round_id=rnd.id, material_id=ids[p.code], rank=p.rank,
                            score=store_value(p.score), reason=p.reason))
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
    """Pick enough materials to reach `budget` by the round's strategy; one transaction.  The cold
    start (round 0 with too few labels, no model) picks the same way, from unscored candidates."""
    camp, rnd = _load(step)
    t0 = time.perf_counter()
    with step.cat.session() as s:
        if s.scalar(select(Selection.id).where(Selection.round_id == rnd.id).limit(1)) is not None:
            raise UmatError(f"round {rnd.index} already has selections but is still 'selecting'")
        p = pool(s, camp)
        table, best = _candidates(s, rnd, p)
    sizes = Counter(p.family.values())
    # The campaign's strategy takes its parameters; the cold start (round 0, so seeded by the
    # campaign's seed alone) takes none.
    params = step.setting(camp, "strategy_params") if strategy_class(rnd.strategy).uses_model else None
    strategy = get_strategy(rnd.strategy, seed=camp.seed + rnd.index, params=params)
    k = _k(p, budget)
    if strategy.needs_embeddings and k:
        table = _embedded(step, camp, rnd, table, strategy)
    picks = strategy.select(table, k, measured=p.labeled_by_family(), family_sizes=sizes)
    _thumbnails(step, camp, rnd, picks, {code: sc.map_sha256 for code, sc in best.items()})
    what = f"{rnd.strategy}, to reach" if strategy.uses_model else "cold start to reach"
    return _commit_picks(step, rnd, picks, t0, f"{what} {budget:g}%")
