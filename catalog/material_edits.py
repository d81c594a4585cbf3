"""A curator's corrections of a material: a new family, a new code, retirement.  History is kept:
each change is an event in the log (`material.set_family`, `material.rename`, `material.retire`),
and nothing is deleted.  A retired material leaves every campaign's pool from the next round on
(pipelines.campaigns.pool); its open requests are marked skipped.

Which edits are refused because a round used the material is the caller's to decide
(pipelines.material_edits, which also reads the rounds' frozen training sets); this module says
what the catalog's own rows record: the rounds that scored it, picked it or were evaluated on it.
"""

from __future__ import annotations

from datetime import datetime, timezone

from sqlalchemy import select
from sqlalchemy.orm import Session

from catalog.db import Transaction
from catalog.errors import CatalogConflict, UnknownMaterial
from catalog.models import Campaign, Material, Round, Scan, Score, Selection, get_family
from catalog.names import check_code, check_family

#: (campaign name, round index): how a round is named in the uses of a material.
RoundName = tuple[str, int]


def get_material(session: Session, code: str, *, for_update: bool = False) -> Material:
    """The material `code` (its row locked on PostgreSQL with `for_update`); UnknownMaterial if none."""
    query = select(Material).where(Material.code == code)
    material = session.scalar(query.with_for_update() if for_update else query)
    if material is None:
        raise UnknownMaterial(f"no material with code {code!r} (`umat-al materials` lists them)")
    return material


def _rounds(session: Session, query) -> list[RoundName]:
    """(campaign, round) of `query`, a select from Round joined to what records the material."""
    rows = session.execute(query.join(Campaign, Round.campaign_id == Campaign.id).distinct()).all()
    return sorted((name, int(index)) for name, index in rows)


def _round_names():
    return select(Campaign.name, Round.index).select_from(Round)


def rounds_that_scored(session: Session, material: Material) -> list[RoundName]:
    return _rounds(session, _round_names().join(Score, Score.round_id == Round.id)
                   .join(Scan, Score.scan_id == Scan.id).where(Scan.material_id == material.id))


def rounds_that_picked(session: Session, material: Material) -> list[RoundName]:
    return _rounds(session, _round_names().join(Selection, Selection.round_id == Round.id)
                   .where(Selection.material_id == material.id))


def rounds_evaluated_on(session: Session, material: Material) -> list[RoundName]:
    """The rounds whose test metrics (Round.metrics["per_material"]) include the material."""
    out = []
    for name, index, metrics in session.execute(
            select(Campaign.name, Round.index, Round.metrics).join(Campaign, Round.campaign_id == Campaign.id)
            .where(Round.metrics.is_not(None))):
        rows = (metrics or {}).get("per_material") or []
        if any(isinstance(row, dict) and row.get("code") == material.code for row in rows):
            out.append((name, int(index)))
    return sorted(out)


def set_family(tx: Transaction, material: Material, family: str) -> bool:
    """Move `material` to `family` (BadName, UnknownFamily); False where it is there already."""
    target = get_family(tx.session, check_family(family))
    if target.id == material.family_id:
        return False
    before = material.family.name
    material.family_id = target.id
    tx.session.flush()
    tx.session.refresh(material)
    tx.event("material.set_family", material.code, material_id=material.id, before=before, after=target.name)
    return True


def check_new_code(session: Session, material: Material, new: str) -> str:
    """`new` if `material` may take it: the code rules (BadName), not its code, not taken (CatalogConflict)."""
    check_code(new)
    if new == material.code:
        raise CatalogConflict(f"{new!r} is already this material's code; nothing to rename")
    if session.scalar(select(Material.id).where(Material.code == new)) is not None:
        raise CatalogConflict(f"a material with code {new!r} already exists; pick another code")
    return new


def rename(tx: Transaction, material: Material, new: str) -> None:
    """Give `material` the code `new` (checked: check_new_code)."""
    before = material.code
    material.code = check_new_code(tx.session, material, new)
    tx.session.flush()
    tx.event("material.rename", before, material_id=material.id, before=before, after=new)


def retire(tx: Transaction, material: Material, reason: str) -> list[RoundName]:
    """Retire `material`; its open requests become skipped.  Returns the rounds whose request was skipped.

    CatalogConflict if it is retired already (when, and why, are in the message)."""
    if material.retired_at is not None:
        raise CatalogConflict(f"{material.code} was retired already, at {material.retired_at:%Y-%m-%d %H:%M} UTC "
                              f"({material.retired_reason or 'no reason given'})")
    now = datetime.now(timezone.utc)
    material.retired_at, material.retired_reason = now, reason
    skipped = _skip_open_requests(tx, material, reason, now)
    tx.event("material.retire", material.code, material_id=material.id, reason=reason,
             requests_skipped=[f"{name}/{index}" for name, index in skipped])
    return skipped


def _skip_open_requests(tx: Transaction, material: Material, reason: str, now: datetime) -> list[RoundName]:
    skipped = []
    for sel, name, index in tx.session.execute(
            select(Selection, Campaign.name, Round.index).join(Round, Selection.round_id == Round.id)
            .join(Campaign, Round.campaign_id == Campaign.id)
            .where(Selection.material_id == material.id, Selection.status == "requested")).all():
        sel.status, sel.status_reason, sel.updated_at = "skipped", f"retired: {reason}", now
        tx.event("selection.skipped", material.code, campaign=name, round_id=sel.round_id,
                 reason=f"retired: {reason}")
        skipped.append((name, int(index)))
    return sorted(skipped)
