"""The round report: what a lab manager reads after each round (report.html + report.json).

`write_round_report(cat, round_id)` gathers, from the catalog, the round's metrics on the test
split, the campaign's earlier rounds (and the other campaigns on the same catalog, one line per
strategy), the picks with their thumbnails and Mitsuba previews, the pool's feature-space map,
the training curve, timings and the model's identity; it writes both files atomically into
`runs_dir(cat)/<campaign>/round-<index>/`, the HTML first (report.json then says the pair is
whole: `pipelines.workspace.report_written`).  Every accuracy number stands beside the trivial
predictor's (flat normals, the pool's mean roughness and specular) with the skill, for every map
(pipelines.report_baselines); a round whose model does not beat it on any map gets a red banner at
the top, and so does one whose σ_BRDF ranks the test errors worse than a random ranking (AUSE), and
a round evaluated on no test material at all (a library too small for a test split: nothing on the
page measures it).  The budget panels draw the trivial predictor's line on a scale from 0; changes
of correlations since the previous round are differences; the picks lead with the expected L_BRDF
(σ_BRDF read by the round's calibration) and keep σ_BRDF as a detail; thumbnails, previews and the
validation curve are found again wherever the round wrote them (pipelines.report_files).
Pieces that are absent (a round still training, the final round that picks nothing, an older
round evaluated before the trivial predictor and the sparsification curve were measured) are
said so in words or shown as "—"; where Mitsuba is not installed, the picks table says once how
to install it instead of showing previews.  Where the campaign's stopping rule judged the round
before it picked (pipelines.stopping), the report says its verdict; where it stopped the
campaign, the summary says why.
"""

from __future__ import annotations

import math
import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import func, select

from catalog.db import Catalog, shown
from catalog.models import Campaign, Family, Material, Measurement, Round, Scan, Score, Selection
from pipelines import plots
from pipelines.campaigns import get_campaign, is_cold_start, next_budget, pool
from pipelines.formatting import (dump_json, fmt, fmt_pct_change, is_number, pct_change, render_template,
                                  trained_on)
from pipelines.report_baselines import MAP_SKILLS, behind_trivial, changes, ranking_behind_random, skills
from pipelines.report_files import find_image, shown_path, validation_curve
from pipelines.round_metrics import FIRST_TEST_AT, round_calibration
from pipelines.workspace import PREVIEWS, REPORT_HTML, REPORT_JSON, THUMBS, round_dir, run_folder
from umat_al.calibration import Calibration, expected_error
from umat_al.cold_start import TypiclustColdStart
from umat_al.errors import UmatError
from umat_al.io import atomic_bytes
from umat_al.maps import MAPS
from umat_al.metric_names import TRIVIAL_KEYS

class ReportUnavailable(UmatError):
    """There is no round (with metrics) to report on for the campaign/round asked for."""


# --- finding a round ---------------------------------------------------------------------------

def find_round(cat: Catalog, *, campaign: str | None = None, index: int | None = None) -> int:
    """The id of the round to report: that campaign's round `index`, else its latest with metrics.

    Without `campaign`, the catalog must hold exactly one campaign.
    """
    with cat.session() as s:
        camp = get_campaign(s, campaign)
        campaign = camp.name
        rounds = list(s.scalars(select(Round).where(Round.campaign_id == camp.id).order_by(Round.index)))
        if index is not None:
            for r in rounds:
                if r.index == index:
                    return r.id
            have = ", ".join(str(r.index) for r in rounds) or "none yet"
            raise ReportUnavailable(f"campaign {campaign!r} has no round {index} (rounds: {have})")
        with_metrics = [r for r in rounds if r.metrics]
        if not with_metrics:
            raise ReportUnavailable(
                f"campaign {campaign!r} has no evaluated round yet"
                + (f" (round {rounds[-1].index} is {rounds[-1].state})" if rounds else "")
                + "; run `umat-al round run` first, or pass --round N")
        return with_metrics[-1].id


# --- gathering ---------------------------------------------------------------------------------

def _history(s, campaign_id: int) -> dict[str, list[dict]]:
    """Every campaign's evaluated rounds on this catalog (this one first): label -> points by budget."""
    series: dict[str, list[dict]] = {}
    campaigns = list(s.scalars(select(Campaign).order_by(Campaign.id != campaign_id, Campaign.name)))
    for camp in campaigns:
        pts = [{"index": r.index, "budget": r.budget, "n_train": (r.metrics or {}).get("n_train"),
                "test": dict((r.metrics or {}).get("test", {}))}
               for r in s.scalars(select(Round).where(Round.campaign_id == camp.id).order_by(Round.index))
               if r.metrics]
        if pts:
            series[series_label(camp)] = pts
    return series


def series_label(camp: Campaign) -> str:
    """How a campaign's line is named: its name, with its strategy unless the name says it."""
    return camp.name if camp.strategy in camp.name else f"{camp.name} ({camp.strategy})"


def _by_family(per_material: list[dict]) -> list[dict]:
    groups: dict[str, list[dict]] = defaultdict(list)
    for row in per_material:
        groups[row.get("family", "?")].append(row)
    out = []
    for fam in sorted(groups):
        rows = groups[fam]
        entry: dict[str, Any] = {"family": fam, "n": len(rows)}
        for key in ("l_brdf", "angular_deg", "rough_l1", "spec_l1", "sigma_brdf"):
            vals = [r[key] for r in rows if is_number(r.get(key))]
            entry[key] = statistics.fmean(vals) if vals else None
        out.append(entry)
    return out


def _picks(cat: Catalog, s, rnd: Round, folder: Path) -> list[dict]:
    """The round's selections by rank, with their scores, expected error and the images of them
    (pipelines.report_files: relative to the round `folder` where they are in it; None where there is none)."""
    cal = round_calibration(rnd.metrics)
    ckpt = rnd.checkpoint.path if rnd.checkpoint is not None else None

    def image(kind: str, code: str) -> str | None:
        return shown_path(find_image(cat, rnd.campaign.name, rnd.index, ckpt, kind, code), folder)

    scores: dict[int, Score] = {}
    q = (select(Score, Scan.material_id).join(Scan, Score.scan_id == Scan.id)
         .where(Score.round_id == rnd.id))
    for score, material_id in s.execute(q):
        if material_id not in scores or score.sigma_brdf > scores[material_id].sigma_brdf:
            scores[material_id] = score
    q = (select(Selection, Material.code, Family.name).join(Material, Selection.material_id == Material.id)
         .join(Family, Material.family_id == Family.id).where(Selection.round_id == rnd.id)
         .order_by(Selection.rank))
    picks = []
    for sel, code, family in s.execute(q):
        sc = scores.get(sel.material_id)
        picks.append({"rank": sel.rank, "code": code, "family": family, "score": sel.score,
                      "reason": sel.reason, "status": sel.status, "status_reason": sel.status_reason,
                      "sigma_brdf": sc.sigma_brdf if sc else None,
                      **{m.score_column: getattr(sc, m.score_column) if sc else None for m in MAPS},
                      **dict(zip(("expected_l_brdf", "expected_low", "expected_high"),
                                 expected_error(cal, sc.sigma_brdf if sc else None))),
                      "thumbnail": image(THUMBS, code), "preview": image(PREVIEWS, code)})
    return picks


def _previews(rnd: Round, picks: list[dict]) -> dict | None:
    """What the picks table says of its rendered previews: None for a round without a model (the
    cold start: nothing to predict), else the renderer here and how to install it where it is absent."""
    from umat_al import preview

    if rnd.checkpoint_id is None:
        return None
    version = preview.version()
    return {"renderer": f"Mitsuba {version} {preview.VARIANT}" if version else None, "install": preview.INSTALL,
            "missing": sum(1 for p in picks if not p["preview"])}


def _score_summary(s, rnd: Round) -> dict | None:
    """σ_BRDF over the round's scored pool scans, and the expected L_BRDF (with its interval) that
    the round's calibration reads from their median, least and most (None: not calibrated)."""
    vals = list(s.scalars(select(Score.sigma_brdf).where(Score.round_id == rnd.id)))
    vals = [v for v in vals if math.isfinite(v)]
    if not vals:
        return None
    cal = round_calibration(rnd.metrics)
    out = {"n_scored": len(vals), "sigma_brdf_mean": statistics.fmean(vals),
           "sigma_brdf_median": statistics.median(vals), "sigma_brdf_min": min(vals),
           "sigma_brdf_max": max(vals), "level": cal.level if cal else None}
    for name, sigma in (("median", out["sigma_brdf_median"]), ("min", min(vals)), ("max", max(vals))):
        out[f"expected_{name}"], out[f"expected_{name}_low"], out[f"expected_{name}_high"] = expected_error(cal, sigma)
    return out


def _counts(s, camp: Campaign) -> dict[str, int]:
    """The pool as this campaign sees it now (its labels may be the catalog's or only its own)."""
    p = pool(s, camp)
    test = select(func.count(Material.id)).where(Material.split == "test")
    measured = test.where(select(Measurement.id).where(Measurement.material_id == Material.id).exists())
    return {"pool": p.size, "pool_labeled": len(p.labeled), "pool_requested": len(p.requested),
            "test": int(s.scalar(test) or 0), "test_measured": int(s.scalar(measured) or 0)}


def _summary(d: dict) -> str:
    c, r, m = d["campaign"], d["round"], d["metrics"]
    head = f"Round {r['index']} of campaign {c['name']} (strategy {c['strategy']})"
    if d["cold_start"]:
        how = (f", the most typical scan of each of {len(d['picks'])} clusters of the pool,"
               if r.get("strategy") == TypiclustColdStart.name else " at random, stratified by family,")
        picked = (f"picked {len(d['picks'])} materials{how} to reach "
                  f"{fmt(d['next_budget'])}% of the pool") if d["picks"] else f"nothing picked yet (state: {r['state']})"
        return f"{head}: cold start, too few measured materials to train a model; {picked}."
    if not m:
        state = r["state"] + (f": {r['error']}" if r.get("error") else "")
        return f"{head}: not evaluated yet (state: {state})."
    test = m.get("test", {})
    parts = [trained_on(m.get("n_train"), m.get("n_validation"), r["budget"],
                        chose=m["chose_checkpoint"])]
    n_test = len(m.get("per_material", []))
    lb = f"L_BRDF on {n_test} test materials {fmt(test.get('l_brdf'))}"
    if d["previous"] is not None:
        lb += f" ({fmt_pct_change(d['previous']['l_brdf_change'])} vs round {d['previous']['index']})"
    parts.append(lb)
    if test.get("angular_deg") is not None:
        parts.append(f"normals off by {fmt(test.get('angular_deg'), 3)}° on average")
    gains = [(MAP_SKILLS[k], v) for k, v in d["skills"].items() if v is not None]
    if gains:
        said = [f"{fmt(v, 3)} on {label}" for label, v in gains]
        parts.append("skill over the trivial predictor " + (", ".join(said[:-1]) + " and " if len(said) > 1 else "")
                     + said[-1])
    if d["ranking_behind_random"]:
        rank = d["ranking_behind_random"]
        parts.append(f"σ_BRDF ranks the test errors worse than a random ranking (AUSE {fmt(rank['ause'], 3)} "
                     f"against {fmt(rank['ause_random'], 3)})")
    stop = d["stop"] or {}
    if stop.get("stop"):
        parts.append(f"the campaign stopped here by its stopping rule, picking nothing: {stop['why']}")
    elif d["picks"]:
        parts.append(f"picked {len(d['picks'])} for measurement"
                     + (f" (to reach {fmt(d['next_budget'])}%)" if d["next_budget"] is not None else ""))
    elif d["next_budget"] is None:
        parts.append("final budget: nothing to pick")
    else:
        parts.append(f"nothing picked yet (state: {r['state']})")
    return f"{head}: " + "; ".join(parts) + "."


def round_report_data(cat: Catalog, round_id: int) -> dict[str, Any]:
    """Everything the report shows, as JSON-ready data (report.json holds exactly this)."""
    with cat.session() as s:
        rnd = s.get(Round, round_id)
        if rnd is None:
            raise ReportUnavailable(f"no round with id {round_id} in {shown(cat.url)}")
        camp = rnd.campaign
        folder = round_dir(cat, camp.name, rnd.index)
        metrics = dict(rnd.metrics or {})
        earlier = [r for r in camp.rounds if r.index < rnd.index and r.metrics]
        prev = earlier[-1] if earlier else None
        picks = _picks(cat, s, rnd, folder)
        picked = {p["code"] for p in picks}
        embedding = metrics.get("embedding") or None
        if embedding:
            embedding = {**embedding, "points": [
                {**p, "picked": (p["code"] in picked) if picks else bool(p.get("picked"))}
                for p in embedding.get("points", [])]}
        ckpt = rnd.checkpoint
        model = dict(metrics.get("model") or {})
        if ckpt is not None:
            model.setdefault("checkpoint", ckpt.path)
            model.setdefault("sha256", ckpt.sha256)
            model.setdefault("preset", ckpt.preset)
            model.setdefault("steps", ckpt.step)
        timings = dict(rnd.timings or {})
        data: dict[str, Any] = {
            "campaign": {"name": camp.name, "label": series_label(camp), "strategy": camp.strategy,
                         "budgets": list(camp.budgets), "labels": (camp.settings or {}).get("labels", "catalog"),
                         "preset": camp.preset, "steps": camp.steps, "seed": camp.seed,
                         "warm_start": camp.warm_start},
            "round": {"id": rnd.id, "index": rnd.index, "budget": rnd.budget, "strategy": rnd.strategy,
                      "state": rnd.state, "error": rnd.error,
                      "started_at": rnd.started_at.isoformat() if rnd.started_at else None,
                      "finished_at": rnd.finished_at.isoformat() if rnd.finished_at else None,
                      "rounds_in_campaign": len(camp.rounds)},
            "counts": _counts(s, camp),
            "metrics": {"n_train": metrics.get("n_train"), "n_validation": metrics.get("n_validation"),
                        "chose_checkpoint": metrics.get("chose_checkpoint", True),  # rounds before: chose
                        "test": dict(metrics.get("test") or {}),
                        "per_material": list(metrics.get("per_material") or []),
                        "sparsification": metrics.get("sparsification")} if metrics else None,
            "skills": skills(metrics.get("test") or {}) if metrics else {},
            "behind_trivial": behind_trivial(metrics.get("test") or {}),
            "ranking_behind_random": ranking_behind_random(metrics.get("test") or {}),
            "untested": bool(metrics.get("test")) and not metrics.get("per_material"),
            "first_test_at": FIRST_TEST_AT,
            "previous": None,
            "by_family": _by_family(list(metrics.get("per_material") or [])),
            "history": (history := _history(s, camp.id)),
            "budget_has_test": any(is_number(v) for pts in history.values() for p in pts
                                   for k, v in p["test"].items() if k in plots.METRICS),
            "cold_start": is_cold_start(rnd),
            "next_budget": next_budget(camp, rnd),
            "picks": picks,
            "previews": _previews(rnd, picks),
            "scores": _score_summary(s, rnd),
            "embedding": embedding,
            "calibration": metrics.get("calibration"),
            "stop": metrics.get("stop"),
            "train_curve": list(metrics.get("train_curve") or []),
            "val_curve": validation_curve(run_folder(cat, ckpt.path) if ckpt is not None else None,
                                          metrics.get("val_curve")),
            "checkpoint_step": model.get("steps"),
            "timings": timings,
            "total_s": sum(v for v in timings.values() if isinstance(v, (int, float))) if timings else None,
            "model": model or None,
        }
        if prev is not None:
            ptest = (prev.metrics or {}).get("test", {})
            data["previous"] = {
                "index": prev.index, "budget": prev.budget, "test": dict(ptest),
                "l_brdf_change": pct_change(data["metrics"]["test"].get("l_brdf") if data["metrics"] else None,
                                            ptest.get("l_brdf")),
                "changes": changes(data["metrics"]["test"] if data["metrics"] else {}, ptest, plots.METRICS)}
    data["summary"] = _summary(data)
    return data


# --- writing -----------------------------------------------------------------------------------

def _figures(d: dict) -> dict[str, str | None]:
    m = d["metrics"]
    per = m["per_material"] if m else []
    label = d["campaign"]["label"]
    return {
        "budget": plots.budget_curves(d["history"], highlight=label, marker_budget=d["round"]["budget"])
        if d["budget_has_test"] else None,
        "sigma_vs_error": plots.sigma_vs_error(per, r=m["test"].get("pearson_sigma_lbrdf"),
                                               sparsification=m.get("sparsification"), ause=m["test"].get("ause"),
                                               ause_random=m["test"].get("ause_random"))
        if any(p.get("sigma_brdf") is not None for p in per) else None,
        "families": plots.family_bars(d["by_family"]) if d["by_family"] else None,
        "reliability": _reliability_figure(d["calibration"], per),
        "embedding": plots.embedding_map(d["embedding"]["points"], method=d["embedding"].get("method", "pca"))
        if d["embedding"] and d["embedding"].get("points") else None,
        "train_curve": plots.training_curve(d["train_curve"], val=d["val_curve"], checkpoint_step=d["checkpoint_step"])
        if d["train_curve"] or d["val_curve"] else None,
    }


def _reliability_figure(calibration: dict | None, per: list[dict]) -> str | None:
    """The calibration panel's plot, where the round fitted one and tested it."""
    if not calibration or not calibration.get("fit") or not (calibration.get("test") or {}).get("n"):
        return None
    cal = Calibration.from_dict(calibration["fit"])
    seen = [p["sigma_brdf"] for p in per + calibration["validation"] if is_number(p.get("sigma_brdf"))]
    pad = 0.1 * (max(seen) - min(seen)) + 1e-3
    sigma = np.linspace(min(seen) - pad, max(seen) + pad, 60)
    low, high = cal.interval(sigma)
    curve = {"sigma": sigma, "expected": cal.expected(sigma), "low": low, "high": high}
    return plots.reliability(per, calibration["validation"], curve, calibration["test"]["bins"], level=cal.level)


def _images(folder: Path, picks: list[dict], key: str) -> dict[str, str]:
    """code -> data URI of each pick's `key` image ("thumbnail", "preview") that exists."""
    return {p["code"]: plots.png_uri((folder / p[key]).read_bytes()) for p in picks if p[key]}


def write_round_report(cat: Catalog, round_id: int) -> Path:
    """Write report.html and report.json for the round; return the HTML's path."""
    data = round_report_data(cat, round_id)
    folder = round_dir(cat, data["campaign"]["name"], data["round"]["index"])
    picks = data["picks"]
    html = render_template("round_report.html", d=data, maps=MAPS, fig=_figures(data), thumbs=_images(folder, picks, "thumbnail"),
                  previews=_images(folder, picks, "preview"),
                  metric_labels=plots.METRICS, trivial_names=TRIVIAL_KEYS, skill_names=MAP_SKILLS)
    folder.mkdir(parents=True, exist_ok=True)
    # the page first: report.json says the pair is whole (workspace.report_written)
    atomic_bytes(folder / REPORT_HTML, html.encode(), fsync=True)
    atomic_bytes(folder / REPORT_JSON, dump_json(data), fsync=True)
    return folder / REPORT_HTML
