"""The test split: fixed once per material, stratified by family, deterministic for a seed.

The catalog records the lab's split rule (a test share and a minimum per family, the `settings`
table); new materials are split by it.  A lab may also name its test swatches (`set_split`) and
top up the existing families to a new rule (`apply_rule`), both refused once a round has used
the split (`split_in_use`): its metrics were measured on that test split and its picks made
from that pool.
"""

from __future__ import annotations

import hashlib
import math
from collections import defaultdict
from collections.abc import Iterable
from dataclasses import dataclass

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from catalog.errors import CatalogConflict, CatalogError
from catalog.models import SPLITS, Campaign, Family, Material, Round, Setting

DEFAULT_SHARE = 0.1
SHARE_SETTING = "split.test_share"
MINIMUM_SETTING = "split.test_min"


class BadSplitRule(CatalogError, ValueError):
    """A test share outside [0, 1], a negative minimum, an unknown code or split."""

    exit_code = 2


class SplitInUse(CatalogConflict):
    """The split cannot change: a round has already used it."""


@dataclass(frozen=True)
class SplitRule:
    """Per family of n materials: round(share·n) test materials (Python's round, half to even),
    and at least `minimum` of them while the family keeps one material in the pool."""

    share: float = DEFAULT_SHARE
    minimum: int = 0

    def target(self, n: int) -> int:
        floor = min(self.minimum, n - 1) if n > 1 else 0
        return max(round(self.share * n), floor)

    def words(self) -> str:
        return f"share {self.share:g}, at least {self.minimum} a family"


def check_rule(share: float | None, minimum: int | None, base: SplitRule | None = None) -> SplitRule:
    """`base` (default: the default rule) with `share` and `minimum` where given, checked."""
    base = base or SplitRule()
    share = base.share if share is None else float(share)
    minimum = base.minimum if minimum is None else minimum
    if not (math.isfinite(share) and 0.0 <= share <= 1.0):
        raise BadSplitRule(f"test share {share:g} must be within [0, 1] (the fraction of each family that is "
                           f"tested: 0.1 is a tenth)")
    if int(minimum) != minimum or minimum < 0:
        raise BadSplitRule(f"test minimum {minimum} must be a whole number of materials, 0 or more")
    return SplitRule(share, int(minimum))


def read_rule(session: Session) -> SplitRule:
    """The catalog's recorded rule; the default where none is recorded."""
    rows = dict(session.execute(select(Setting.name, Setting.value)
                                .where(Setting.name.in_([SHARE_SETTING, MINIMUM_SETTING]))).all())
    return SplitRule(float(rows.get(SHARE_SETTING, DEFAULT_SHARE)), int(rows.get(MINIMUM_SETTING, 0)))


def record_rule(session: Session, rule: SplitRule) -> None:
    """Record `rule` as the catalog's: every later import splits its new materials by it."""
    session.merge(Setting(name=SHARE_SETTING, value=repr(rule.share)))
    session.merge(Setting(name=MINIMUM_SETTING, value=str(rule.minimum)))
    session.flush()


def split_key(seed: int, code: str) -> str:
    """The order in which new materials of a family are drawn for the test split."""
    return hashlib.sha256(f"{seed}:{code}".encode()).hexdigest()


def assign_splits(session: Session, materials: Iterable[Material], *, seed: int = 0,
                  fraction: float | None = None, rule: SplitRule | None = None) -> None:
    """Give newly created `materials` their split; existing materials never change.

    Per family, the target test count is `rule.target(n)` (the catalog's recorded rule unless
    given; `fraction` alone: that share, no minimum) with n counting existing and new materials
    together; as many new materials as are needed to reach it become 'test', the ones with the
    smallest `sha256(f"{seed}:{code}")`, and the rest 'pool'.  If the family already has as many
    test materials as the target, every new one goes to the pool.  The materials must already be
    in `session`.
    """
    if rule is None:
        rule = check_rule(fraction, 0) if fraction is not None else read_rule(session)
    new = list(materials)
    if not new:
        return
    session.flush()  # ids and family ids for materials (and families) created just now
    by_family: dict[int, list[Material]] = defaultdict(list)
    for m in new:
        by_family[m.family_id].append(m)
    in_use = Material.retired_at.is_(None)  # a retired material counts towards no target
    totals = dict(session.execute(
        select(Material.family_id, func.count()).where(Material.family_id.in_(by_family), in_use)
        .group_by(Material.family_id)).all())
    tests = dict(session.execute(
        select(Material.family_id, func.count())
        .where(Material.family_id.in_(by_family), Material.split == "test", in_use)
        .group_by(Material.family_id)).all())
    for family_id, members in by_family.items():
        existing_tests = tests.get(family_id, 0) - sum(m.split == "test" for m in members)
        needed = max(0, rule.target(totals[family_id]) - existing_tests)
        ranked = sorted(members, key=lambda m: split_key(seed, m.code))
        for i, m in enumerate(ranked):
            m.split = "test" if i < needed else "pool"
    session.flush()


@dataclass(frozen=True)
class FamilySplit:
    family: str
    materials: int
    test: int


def family_splits(session: Session) -> list[FamilySplit]:
    """Per family with materials in use: how many it has, how many of them are test materials
    (retired ones count in neither)."""
    rows = session.execute(select(Family.name, Material.split, func.count())
                           .join(Material, Material.family_id == Family.id)
                           .where(Material.retired_at.is_(None))
                           .group_by(Family.name, Material.split)).all()
    counts: dict[str, dict[str, int]] = defaultdict(lambda: {"pool": 0, "test": 0})
    for name, split, n in rows:
        counts[name][split] = n
    return [FamilySplit(name, c["pool"] + c["test"], c["test"]) for name, c in sorted(counts.items())]


def split_in_use(session: Session) -> str | None:
    """Why the split can no longer change (the first round that used it), or None."""
    row = session.execute(select(Round.index, Campaign.name).join(Campaign, Round.campaign_id == Campaign.id)
                          .order_by(Round.started_at, Round.id).limit(1)).first()
    if row is None:
        return None
    return (f"round {row[0]} of campaign {row[1]!r} has used the split (it picks from the pool and is "
            f"evaluated on the test materials); a changed split would change what that round means")


def set_split(session: Session, codes: Iterable[str], split: str) -> list[str]:
    """Put the materials `codes` into `split`; the codes that changed.  Nothing changes on an error."""
    if split not in SPLITS:
        raise BadSplitRule(f"split {split!r}: expected one of {', '.join(SPLITS)}")
    codes = list(dict.fromkeys(codes))
    found = {m.code: m for m in session.scalars(select(Material).where(Material.code.in_(codes)))}
    unknown = [c for c in codes if c not in found]
    if unknown:
        raise BadSplitRule(f"no material with code {', '.join(map(repr, unknown))}; nothing was changed "
                           f"(`umat-al materials` lists them)")
    changed = [c for c in codes if found[c].split != split]
    _refuse_if_used(session, changed)
    for c in changed:
        found[c].split = split
    session.flush()
    return changed


def apply_rule(session: Session, rule: SplitRule, *, seed: int = 0) -> list[str]:
    """Record `rule` and top every family up to it: pool materials (smallest keys first) move to
    the test split, never back.  The codes that moved."""
    pool = list(session.scalars(select(Material).where(Material.split == "pool", Material.retired_at.is_(None))))
    assign_splits(session, pool, seed=seed, rule=rule)
    moved = sorted(m.code for m in pool if m.split == "test")
    _refuse_if_used(session, moved)
    record_rule(session, rule)
    return moved


def _refuse_if_used(session: Session, codes: list[str]) -> None:
    why = split_in_use(session) if codes else None
    if why:
        shown = ", ".join(codes[:5]) + (" …" if len(codes) > 5 else "")
        raise SplitInUse(f"cannot change the split of {shown}: {why}; nothing was changed")
