"""The test split: fixed once per material, stratified by family, deterministic for a seed."""

from __future__ import annotations

import hashlib
from collections import defaultdict
from collections.abc import Iterable

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from catalog.models import Material


def split_key(seed: int, code: str) -> str:
    """The order in which new materials of a family are drawn for the test split."""
    return hashlib.sha256(f"{seed}:{code}".encode()).hexdigest()


def assign_splits(session: Session, materials: Iterable[Material], *, seed: int = 0,
                  fraction: float = 0.1) -> None:
    """Give newly created `materials` their split; existing materials never change.

    Per family, the target test count is `round(fraction * n)` (Python's round, half to even)
    with n counting existing and new materials together; as many new materials as are
    needed to reach it become 'test', the ones with the smallest `sha256(f"{seed}:{code}")`,
    and the rest 'pool'.  If the family already has as many test materials as the target,
    every new one goes to the pool.  The materials must already be in `session`.
    """
    if not 0.0 <= fraction <= 1.0:
        raise ValueError(f"test fraction must be within [0, 1], got {fraction}")
    new = list(materials)
    if not new:
        return
    session.flush()  # ids and family ids for materials (and families) created just now
    by_family: dict[int, list[Material]] = defaultdict(list)
    for m in new:
        by_family[m.family_id].append(m)
    totals = dict(session.execute(
        select(Material.family_id, func.count()).where(Material.family_id.in_(by_family))
        .group_by(Material.family_id)).all())
    tests = dict(session.execute(
        select(Material.family_id, func.count())
        .where(Material.family_id.in_(by_family), Material.split == "test")
        .group_by(Material.family_id)).all())
    for family_id, members in by_family.items():
        existing_tests = tests.get(family_id, 0) - sum(m.split == "test" for m in members)
        needed = max(0, round(fraction * totals[family_id]) - existing_tests)
        ranked = sorted(members, key=lambda m: split_key(seed, m.code))
        for i, m in enumerate(ranked):
            m.split = "test" if i < needed else "pool"
    session.flush()
