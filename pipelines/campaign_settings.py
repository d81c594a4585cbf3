"""Changing a campaign's settings after `campaign create`: `umat-al campaign set KEY=VALUE`.

So that a campaign stuck on a setting that cannot work, or one the lab wants to train or
score otherwise from now on, can go on.  A setting changes only where no round's meaning
changes with it:

- the tiles the maps are predicted in (`maps_tile`, `maps_overlap`, and σ's `tile`, `overlap`
  where the maps follow σ's) stay what they are once a round is evaluated: its test metrics were
  measured in them, and `umat-al export` predicts its maps in them;
- how σ_BRDF is measured (`samples`, `score_pixels`, `tile`, `overlap`) does not change inside a
  round that has measured σ with it (its calibration, its test ρ or its scores): a round's
  calibration and its scores are measured alike; the next round measures with the new values;
- where the settings held one that cannot work (a campaign created before they were checked),
  no round measured anything with them, and any settings that work may replace them;
- everything else (training, validation, stopping, the strategy's parameters, thumbnails, the
  side of the σ maps, scoring batches) applies from the next step that reads it; what finished
  rounds recorded stays.

The new settings are checked as at creation (pipelines.recipe.check_settings) and written under
the campaign's lease (a `round run` in progress: CampaignBusy) with a `campaign.settings` event.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from catalog.db import Catalog
from catalog.models import Campaign, Round, Score
from pipelines import lease as leases
from pipelines.campaigns import current_round, get_campaign
from pipelines.recipe import DEFAULTS, check_settings, maps_tiles_of
from pipelines.round_metrics import round_calibration
from umat_al.errors import UmatError
from umat_al.strategies import get_strategy

#: How σ_BRDF is measured: one round's calibration and scores need the same values.
SIGMA_MEASURE = ("samples", "score_pixels", "tile", "overlap")


def change_settings(cat: Catalog, campaign: str | None, changes: dict[str, Any], *,
                    holder: str | None = None, actor: str = "cli") -> str:
    """Apply `changes` (recipe.parse_settings' dict; `train` holds train.KEY) to a campaign's
    settings, or refuse them all (UmatError, nothing written).  Returns what changed, in words."""
    if not changes:
        raise UmatError("give the settings to change as KEY=VALUE, e.g. samples=8")
    with cat.session() as s:
        name = get_campaign(s, campaign).name
    with leases.acquire(cat, name, holder=holder) as lease:
        with cat.transaction(actor=actor) as tx:
            lease.fence(tx.session)
            camp = tx.session.get(Campaign, lease.campaign_id)
            old = dict(camp.settings or {})
            new = {**old, **changes, "train": {**old.get("train", {}), **changes.get("train", {})}}
            _check_change(tx.session, camp, old, new)
            changed = _differences(old, new)
            if not changed:
                return f"campaign {name}: settings unchanged"
            camp.settings = new
            tx.event("campaign.settings", name, changed={k: v for k, (_, v) in changed.items()},
                     previous={k: v for k, (v, _) in changed.items()})
    said = ", ".join(f"{k} {v0!r} -> {v1!r}" for k, (v0, v1) in changed.items())
    return f"campaign {name}: {said}; the next `umat-al round run` uses {'it' if len(changed) == 1 else 'them'}"


def _differences(old: dict[str, Any], new: dict[str, Any]) -> dict[str, tuple[Any, Any]]:
    """{key: (old value, new value)} of every setting (train.KEY for the trainer's) that changes;
    a value never set reads as its default (the trainer's: unset)."""
    keys = [k for k in DEFAULTS if k != "train"]
    out = {k: (old.get(k, DEFAULTS[k]), new.get(k, DEFAULTS[k])) for k in keys}
    out |= {f"train.{k}": (old.get("train", {}).get(k), new["train"].get(k))
            for k in sorted({*old.get("train", {}), *new["train"]})}
    return {k: pair for k, pair in out.items() if pair[0] != pair[1]}


def _check_change(s: Session, camp: Campaign, old: dict[str, Any], new: dict[str, Any]) -> None:
    """UmatError where the new settings cannot work or would change what a round means."""
    from pipelines.experiment import EXPERIMENT_KEY

    if EXPERIMENT_KEY in old:
        record = old[EXPERIMENT_KEY]
        raise UmatError(f"campaign {camp.name} belongs to experiment "
                        f"{record.get('name') if isinstance(record, dict) else record!r}, whose campaigns share "
                        f"their settings; run the experiment again with other settings instead")
    check_settings(new, preset=camp.preset)
    get_strategy(camp.strategy, params=new.get("strategy_params"))
    if not _could_work(old, camp.preset):
        return  # no round measured anything with settings that cannot work: any that can may replace them
    _keep_map_tiles(s, camp, old, new)
    before, after = {**DEFAULTS, **old}, {**DEFAULTS, **new}
    measure = [k for k in SIGMA_MEASURE if before[k] != after[k]]
    rnd = current_round(s, camp)
    if measure and rnd is not None and rnd.state != "done" and _measured_sigma(s, rnd):
        was = ", ".join(f"{k}={before[k]!r}" for k in measure)
        raise UmatError(f"campaign {camp.name}: round {rnd.index} has measured σ_BRDF with {was} (its calibration, "
                        f"test ρ or scores); a change now would measure its scans otherwise; set it once round "
                        f"{rnd.index} is done (the next round measures with it)")


def _could_work(settings: dict[str, Any], preset: str) -> bool:
    try:
        check_settings(settings, preset=preset)
    except UmatError:
        return False
    return True


def _keep_map_tiles(s: Session, camp: Campaign, old: dict[str, Any], new: dict[str, Any]) -> None:
    """UmatError where the maps' tiles would change after a round was evaluated in them."""
    (tile, overlap), (new_tile, new_overlap) = maps_tiles_of(old), maps_tiles_of(new)
    if (tile, overlap) == (new_tile, new_overlap):
        return
    evaluated = s.scalar(select(Round.index).where(Round.campaign_id == camp.id, Round.metrics.is_not(None))
                         .order_by(Round.index).limit(1))
    if evaluated is None:
        return
    follow = {k: old.get(k, DEFAULTS[k]) for k in ("maps_tile", "maps_overlap")} == \
        {k: new.get(k, DEFAULTS[k]) for k in ("maps_tile", "maps_overlap")}
    hint = f" (to change σ's tiles only, set maps_tile={tile} maps_overlap={overlap} too)" if follow else ""
    raise UmatError(f"campaign {camp.name}: the maps are predicted in {tile}² tiles overlapping by {overlap} px, "
                    f"which would become {new_tile}² by {new_overlap}: round {evaluated}'s test metrics were "
                    f"measured in them and `umat-al export` predicts its maps in them{hint}; start another "
                    f"campaign for other map tiles")


def _measured_sigma(s: Session, rnd: Round) -> bool:
    """Whether the round has measured σ: scored a scan, or evaluated σ on test or validation materials."""
    metrics = rnd.metrics or {}
    return bool(metrics.get("per_material")) or round_calibration(metrics) is not None \
        or bool(s.scalar(select(func.count()).select_from(Score).where(Score.round_id == rnd.id)))
