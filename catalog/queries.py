"""Read-only views of the catalog that the CLI and the reports print."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from sqlalchemy import case, exists, func, select
from sqlalchemy.orm import Session

from catalog.errors import UnknownFamily
from catalog.models import Family, Material, Measurement, Scan


@dataclass(frozen=True)
class MaterialRow:
    code: str
    family: str
    group: str
    split: str
    scans: int
    labeled: bool
    retired: bool = False  # `umat-al material retire`: out of every campaign's pool from its next round

    def as_dict(self) -> dict:
        return asdict(self)


def _labeled():
    return exists().where(Measurement.material_id == Material.id)


def materials(session: Session, *, family: str | None = None, labeled: bool | None = None,
              split: str | None = None) -> list[MaterialRow]:
    """Materials ordered by code, filtered by family, labeled state and split."""
    if family is not None and session.scalar(select(Family.id).where(Family.name == family)) is None:
        known = ", ".join(session.scalars(select(Family.name).order_by(Family.name)))
        raise UnknownFamily(f"unknown family {family!r} (known: {known})")
    n_scans = select(func.count(Scan.id)).where(Scan.material_id == Material.id).scalar_subquery()
    q = (select(Material.code, Family.name, Family.group, Material.split, n_scans, _labeled(),
                Material.retired_at.is_not(None))
         .join(Family, Material.family_id == Family.id).order_by(Material.code))
    if family is not None:
        q = q.where(Family.name == family)
    if split is not None:
        q = q.where(Material.split == split)
    if labeled is not None:
        q = q.where(_labeled() if labeled else ~_labeled())
    return [MaterialRow(c, f, g, sp, int(n), bool(lab), bool(ret)) for c, f, g, sp, n, lab, ret in session.execute(q)]


@dataclass(frozen=True)
class FamilyStatus:
    family: str
    group: str
    materials: int
    pool: int
    test: int
    scans: int
    labeled: int
    unlabeled: int
    retired: int = 0  # not in the other counts: out of every pool and the test split (material retire)


def status(session: Session) -> list[FamilyStatus]:
    """Per family: the materials in use (not retired), their split, scans, measured (labeled) and
    unmeasured ones; and how many are retired."""
    rows = []
    active = Material.retired_at.is_(None)
    mats = {fid: (n, t, lab) for fid, n, t, lab in session.execute(
        select(Material.family_id, func.count(Material.id),
               func.sum(case((Material.split == "test", 1), else_=0)),
               func.sum(case((_labeled(), 1), else_=0)))
        .where(active).group_by(Material.family_id))}
    retired = dict(session.execute(select(Material.family_id, func.count(Material.id))
                                   .where(~active).group_by(Material.family_id)).all())
    scans = dict(session.execute(select(Material.family_id, func.count(Scan.id))
                                 .join(Scan, Scan.material_id == Material.id).where(active)
                                 .group_by(Material.family_id)).all())
    for fam in session.scalars(select(Family).order_by(Family.group, Family.name)):
        n, t, lab = mats.get(fam.id, (0, 0, 0))
        n, t, lab = int(n or 0), int(t or 0), int(lab or 0)
        rows.append(FamilyStatus(fam.name, fam.group, n, n - t, t, int(scans.get(fam.id, 0)), lab, n - lab,
                                 int(retired.get(fam.id, 0))))
    return rows

