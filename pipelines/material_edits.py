"""`umat-al material set-family / rename / retire`: a curator's corrections, refused where they
would change what a round that used the material means.

A round *used* a material where it trained on it (the codes frozen in the round's
`data/train.json`), scored one of its scans, picked it (a Selection, whatever became of it), or
was evaluated on it (a test material in the round's per-material metrics).  Then:

- `set-family` and `rename` are refused: the round's records (per-family errors, its training
  set, thumbnails and previews named by code, the worklist it published) would no longer say
  what the round saw.  Retire the material and import the scan again under a new code instead.
- `retire` is refused for a test material a round was evaluated on: the rounds after it would be
  measured on another test set than the ones they are compared with (the report's curve, the
  stopping rule).  Any other material may be retired; the rounds that used it keep their rows.

Each refusal is one line (MaterialInUse, exit code 3) and changes nothing.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

from sqlalchemy import select
from sqlalchemy.orm import Session

from catalog import material_edits as edits
from catalog.db import Catalog
from catalog.errors import MaterialInUse
from catalog.models import Campaign, Material, Round, get_family
from catalog.names import check_family
from pipelines.workspace import round_dir


@dataclass(frozen=True)
class Use:
    """One round's use of a material: `how` is "trained on", "scored", "picked" or "was evaluated on"."""

    campaign: str
    round: int
    how: str

    def __str__(self) -> str:
        return f"campaign {self.campaign} round {self.round} {self.how} it"


def rounds_that_trained_on(cat: Catalog, session: Session, code: str) -> list[edits.RoundName]:
    """The rounds whose frozen training set (`data/train.json`) holds `code`."""
    out = []
    for name, index in session.execute(select(Campaign.name, Round.index).select_from(Round)
                                       .join(Campaign, Round.campaign_id == Campaign.id)
                                       .order_by(Campaign.name, Round.index)).all():
        frozen = round_dir(cat, name, index) / "data" / "train.json"
        try:
            codes = json.loads(frozen.read_text()).get("codes") or []
        except (OSError, ValueError, AttributeError):
            continue
        if code in codes:
            out.append((name, int(index)))
    return out


def uses(cat: Catalog, session: Session, material: Material) -> list[Use]:
    """Every round's use of `material`, in campaign and round order."""
    found = [Use(c, i, "trained on") for c, i in rounds_that_trained_on(cat, session, material.code)]
    found += [Use(c, i, "scored") for c, i in edits.rounds_that_scored(session, material)]
    found += [Use(c, i, "picked") for c, i in edits.rounds_that_picked(session, material)]
    found += [Use(c, i, "was evaluated on") for c, i in edits.rounds_evaluated_on(session, material)]
    return sorted(found, key=lambda u: (u.campaign, u.round))


def _refuse(code: str, what: str, found: list[Use], instead: str) -> MaterialInUse:
    more = f" (and {len(found) - 1} more uses)" if len(found) > 1 else ""
    return MaterialInUse(f"refused: {found[0]}{more}, so {what} {code} would change what that round means; "
                         f"nothing was changed; {instead}")


RETIRE_INSTEAD = "retire it (`umat-al material retire`) and import its scan and maps again under a new code"


def set_family(cat: Catalog, code: str, family: str, *, actor: str = "cli") -> str:
    """Move material `code` to `family`; a line saying what was done."""
    with cat.transaction(actor=actor) as tx:
        material = edits.get_material(tx.session, code, for_update=True)
        get_family(tx.session, check_family(family))  # bad input first: BadName, UnknownFamily
        before = material.family.name
        found = uses(cat, tx.session, material)
        if found and family != before:
            raise _refuse(code, "moving", found, f"{RETIRE_INSTEAD} with --family {family}")
        if not edits.set_family(tx, material, family):
            return f"{code} is in family {family} already; nothing changed"
    return f"{code}: family {before} -> {family}"


def rename(cat: Catalog, old: str, new: str, *, actor: str = "cli") -> str:
    """Give material `old` the code `new`; a line saying what was done."""
    with cat.transaction(actor=actor) as tx:
        material = edits.get_material(tx.session, old, for_update=True)
        edits.check_new_code(tx.session, material, new)
        found = uses(cat, tx.session, material)
        if found:
            raise _refuse(old, "renaming", found, f"{RETIRE_INSTEAD} ({new})")
        edits.rename(tx, material, new)
    return f"renamed {old} -> {new}"


def retire(cat: Catalog, code: str, *, reason: str = "", actor: str = "cli") -> str:
    """Retire material `code`: it leaves every campaign's pool from the next round on; a line saying so."""
    with cat.transaction(actor=actor) as tx:
        material = edits.get_material(tx.session, code, for_update=True)
        evaluated = [u for u in uses(cat, tx.session, material) if u.how == "was evaluated on"]
        if material.split == "test" and evaluated:
            raise MaterialInUse(f"refused: {evaluated[0]} (a test material), so retiring {code} would measure "
                                f"the later rounds on another test set than the finished ones they are compared "
                                f"with; nothing was changed")
        skipped = edits.retire(tx, material, reason.strip())
    note = f"; its requests in {', '.join(f'{c} round {i}' for c, i in skipped)} are skipped" if skipped else ""
    return f"retired {code}: it leaves every campaign's pool from the next round on{note}"
