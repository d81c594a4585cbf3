"""The catalog's tables, as SQLAlchemy 2 typed models.  Every model lives in this one module.

Alembic's `env.py` uses `Base.metadata`; the schema only changes through a revision in
`catalog/migrations/versions/` (the test suite checks that models and migrations agree).
Timestamps are timezone-aware UTC on the way out; a naive datetime going in is taken as UTC.
JSON columns are plain `sqlalchemy.JSON`: assign a new dict/list to change one (in-place
mutation is not tracked).
"""

from __future__ import annotations

from datetime import datetime, timezone
from typing import Any

from sqlalchemy import (JSON, Boolean, CheckConstraint, DateTime, Float, ForeignKey, Integer,
                        MetaData, String, Text, TypeDecorator, UniqueConstraint, select)
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column, relationship

from catalog.errors import CatalogConflict, UnknownFamily
from catalog.names import check_family, check_group

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

#: The paper's 14 families and their groups; the initial migration seeds exactly these.
FAMILIES: dict[str, str] = {
    "crepe": "woven", "jacquard": "woven", "pile": "woven", "plain": "woven",
    "satin": "woven", "twill": "woven",
    "fleece": "knit", "french_terry": "knit", "interlock": "knit", "jersey": "knit",
    "milano": "knit", "pique": "knit", "rib": "knit",
    "leather": "leather",
}
SPLITS = ("pool", "test")
COLOR_SPACES = ("linear", "srgb")
ROUND_STATES = ("training", "scoring", "selecting", "awaiting_labels", "done", "failed")
SELECTION_STATUSES = ("requested", "measured", "skipped")

SHA256 = String(64)


def utcnow() -> datetime:
    return datetime.now(timezone.utc)


def _one_of(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class UtcDateTime(TypeDecorator[datetime]):
    """DateTime that always comes back timezone-aware (UTC), also from SQLite."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            value = value.replace(tzinfo=timezone.utc)
        value = value.astimezone(timezone.utc)
        return value.replace(tzinfo=None) if dialect.name == "sqlite" else value

    def process_result_value(self, value: datetime | None, dialect) -> datetime | None:
        if value is None:
            return None
        return value.replace(tzinfo=timezone.utc) if value.tzinfo is None else value.astimezone(timezone.utc)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING_CONVENTION)


def _created() -> Any:
    return mapped_column(UtcDateTime(), default=utcnow)


class Family(Base):
    """A textile family (crepe, jersey, …) and its group (woven, knit, leather, …)."""

    __tablename__ = "families"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    group: Mapped[str] = mapped_column(String(32))
    created_at: Mapped[datetime] = _created()

    materials: Mapped[list[Material]] = relationship(back_populates="family")


class Material(Base):
    """A swatch, known by the lab's code; its split is fixed once it is assigned; retired, not deleted."""

    __tablename__ = "materials"
    __table_args__ = (CheckConstraint(_one_of("split", SPLITS), name="split"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    code: Mapped[str] = mapped_column(String(200), unique=True)
    family_id: Mapped[int] = mapped_column(ForeignKey("families.id"), index=True)
    split: Mapped[str] = mapped_column(String(8), default="pool")
    notes: Mapped[str] = mapped_column(Text, default="")
    created_at: Mapped[datetime] = _created()
    # Set once by `umat-al material retire` (catalog.material_edits): the material leaves every
    # campaign's pool from the next round on; the rows of the rounds that used it stay.
    retired_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
    retired_reason: Mapped[str | None] = mapped_column(Text)

    family: Mapped[Family] = relationship(back_populates="materials")
    scans: Mapped[list[Scan]] = relationship(back_populates="material", order_by="Scan.id")
    measurements: Mapped[list[Measurement]] = relationship(back_populates="material",
                                                           order_by="Measurement.id")


class Scan(Base):
    """A flatbed image of a material; its bytes are in the store under `sha256`."""

    __tablename__ = "scans"
    __table_args__ = (
        UniqueConstraint("material_id", "sha256"),
        CheckConstraint(_one_of("color_space", COLOR_SPACES), name="color_space"),
        CheckConstraint("width > 0 AND height > 0 AND channels > 0 AND bit_depth > 0", name="positive"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    material_id: Mapped[int] = mapped_column(ForeignKey("materials.id"), index=True)
    sha256: Mapped[str] = mapped_column(SHA256, index=True)
    filename: Mapped[str] = mapped_column(Text)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    channels: Mapped[int] = mapped_column(Integer)
    bit_depth: Mapped[int] = mapped_column(Integer)
    color_space: Mapped[str] = mapped_column(String(16))
    ppi: Mapped[float | None] = mapped_column(Float)
    device: Mapped[str | None] = mapped_column(Text)
    captured_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
    imported_at: Mapped[datetime] = _created()

    material: Mapped[Material] = relationship(back_populates="scans")


class Measurement(Base):
    """Ground-truth maps of a material; the three hashes are equal when one EXR holds all maps."""

    __tablename__ = "measurements"
    __table_args__ = (
        UniqueConstraint("material_id", "normals_sha256", "roughness_sha256", "specular_sha256",
                         name="uq_measurements_maps"),
        CheckConstraint("width > 0 AND height > 0", name="positive"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    material_id: Mapped[int] = mapped_column(ForeignKey("materials.id"), index=True)
    normals_sha256: Mapped[str] = mapped_column(SHA256)
    roughness_sha256: Mapped[str] = mapped_column(SHA256)
    specular_sha256: Mapped[str] = mapped_column(SHA256)
    filename: Mapped[str] = mapped_column(Text)
    width: Mapped[int] = mapped_column(Integer)
    height: Mapped[int] = mapped_column(Integer)
    instrument: Mapped[str | None] = mapped_column(Text)
    measured_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
    imported_at: Mapped[datetime] = _created()

    material: Mapped[Material] = relationship(back_populates="measurements")


class Campaign(Base):
    """One active-learning run; the lease columns say which scheduler is driving it, until when."""

    __tablename__ = "campaigns"

    id: Mapped[int] = mapped_column(primary_key=True)
    name: Mapped[str] = mapped_column(String(200), unique=True)
    strategy: Mapped[str] = mapped_column(String(64))
    budgets: Mapped[list[float]] = mapped_column(JSON)
    preset: Mapped[str] = mapped_column(String(64))
    steps: Mapped[int] = mapped_column(Integer)
    seed: Mapped[int] = mapped_column(Integer, default=0)
    warm_start: Mapped[bool] = mapped_column(Boolean, default=False)
    settings: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = _created()
    lease_holder: Mapped[str | None] = mapped_column(String(200))
    lease_acquired_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
    lease_expires_at: Mapped[datetime | None] = mapped_column(UtcDateTime())

    rounds: Mapped[list[Round]] = relationship(back_populates="campaign", order_by="Round.index")


class Round(Base):
    """One train → score → select step of a campaign, at a labelled-budget percent."""

    __tablename__ = "rounds"
    __table_args__ = (
        UniqueConstraint("campaign_id", "index"),
        CheckConstraint(_one_of("state", ROUND_STATES), name="state"),
        CheckConstraint("budget > 0 AND budget <= 100", name="budget"),
        CheckConstraint('"index" >= 0', name="index"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    campaign_id: Mapped[int] = mapped_column(ForeignKey("campaigns.id"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    budget: Mapped[float] = mapped_column(Float)
    strategy: Mapped[str] = mapped_column(String(64))
    state: Mapped[str] = mapped_column(String(32), default="training")
    # use_alter: rounds and checkpoints refer to each other; this key is added after both exist.
    checkpoint_id: Mapped[int | None] = mapped_column(
        ForeignKey("checkpoints.id", use_alter=True), index=True)
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    timings: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    started_at: Mapped[datetime] = mapped_column(UtcDateTime(), default=utcnow)
    finished_at: Mapped[datetime | None] = mapped_column(UtcDateTime())
    error: Mapped[str | None] = mapped_column(Text)

    campaign: Mapped[Campaign] = relationship(back_populates="rounds")
    checkpoint: Mapped[Checkpoint | None] = relationship(foreign_keys=[checkpoint_id], post_update=True)
    scores: Mapped[list[Score]] = relationship(back_populates="round")
    selections: Mapped[list[Selection]] = relationship(back_populates="round", order_by="Selection.rank")


class Checkpoint(Base):
    """A trained model: its run directory, the weights' hash, how it was trained."""

    __tablename__ = "checkpoints"
    __table_args__ = (CheckConstraint("step >= 0", name="step"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    campaign_id: Mapped[int | None] = mapped_column(ForeignKey("campaigns.id"), index=True)
    round_id: Mapped[int | None] = mapped_column(ForeignKey("rounds.id"), index=True)
    path: Mapped[str] = mapped_column(Text)
    sha256: Mapped[str | None] = mapped_column(SHA256)
    preset: Mapped[str] = mapped_column(String(64))
    step: Mapped[int] = mapped_column(Integer, default=0)
    config: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    created_at: Mapped[datetime] = _created()

    campaign: Mapped[Campaign | None] = relationship()
    round: Mapped[Round | None] = relationship(foreign_keys=[round_id])


class Score(Base):
    """A round's uncertainty for one pool scan: σ_BRDF, per-map σ, the stored σ pixel map, and
    the scan's embedding (the model's `Generator.embed` vector, a JSON list of floats; NULL in
    rounds scored before embeddings were kept, or where it was not finite)."""

    __tablename__ = "scores"
    __table_args__ = (UniqueConstraint("round_id", "scan_id"),)

    id: Mapped[int] = mapped_column(primary_key=True)
    round_id: Mapped[int] = mapped_column(ForeignKey("rounds.id"))
    scan_id: Mapped[int] = mapped_column(ForeignKey("scans.id"), index=True)
    sigma_brdf: Mapped[float] = mapped_column(Float)
    sigma_normals: Mapped[float] = mapped_column(Float)
    sigma_rough: Mapped[float] = mapped_column(Float)
    sigma_spec: Mapped[float] = mapped_column(Float)
    map_sha256: Mapped[str | None] = mapped_column(SHA256)
    embedding: Mapped[list[float] | None] = mapped_column(JSON)
    created_at: Mapped[datetime] = _created()

    round: Mapped[Round] = relationship(back_populates="scores")
    scan: Mapped[Scan] = relationship()


class Selection(Base):
    """A material a round asks the lab to measure, with why, and what became of the request."""

    __tablename__ = "selections"
    __table_args__ = (
        UniqueConstraint("round_id", "material_id"),
        CheckConstraint(_one_of("status", SELECTION_STATUSES), name="status"),
    )

    id: Mapped[int] = mapped_column(primary_key=True)
    round_id: Mapped[int] = mapped_column(ForeignKey("rounds.id"))
    material_id: Mapped[int] = mapped_column(ForeignKey("materials.id"), index=True)
    rank: Mapped[int] = mapped_column(Integer)
    score: Mapped[float] = mapped_column(Float)
    reason: Mapped[str] = mapped_column(Text, default="")
    status: Mapped[str] = mapped_column(String(16), default="requested")
    status_reason: Mapped[str | None] = mapped_column(Text)
    updated_at: Mapped[datetime] = mapped_column(UtcDateTime(), default=utcnow, onupdate=utcnow)

    round: Mapped[Round] = relationship(back_populates="selections")
    material: Mapped[Material] = relationship()


class Event(Base):
    """One line of the audit log.  Append-only: the database refuses UPDATE and DELETE."""

    __tablename__ = "events"

    id: Mapped[int] = mapped_column(primary_key=True)
    at: Mapped[datetime] = mapped_column(UtcDateTime(), default=utcnow, index=True)
    actor: Mapped[str] = mapped_column(String(200))
    kind: Mapped[str] = mapped_column(String(64), index=True)
    subject: Mapped[str] = mapped_column(Text, index=True)
    details: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class Setting(Base):
    """A catalog-wide setting by name: where the store and the runs folder are (catalog.locations)."""

    __tablename__ = "settings"

    name: Mapped[str] = mapped_column(String(64), primary_key=True)
    value: Mapped[str] = mapped_column(Text)


def get_family(session: Session, name: str) -> Family:
    """The family called `name`; UnknownFamily (listing the known ones) if there is none."""
    family = session.scalar(select(Family).where(Family.name == name))
    if family is None:
        known = ", ".join(session.scalars(select(Family.name).order_by(Family.name)))
        raise UnknownFamily(f"unknown family {name!r}; known: {known} (check the spelling, or "
                            f"add it: umat-al family add {name} --group GROUP)")
    return family


def add_family(session: Session, name: str, group: str) -> Family:
    """Add a family (or return it if it already exists with this group).

    Names and groups are lower-case slugs (`french_terry`, `knit`; catalog.names): BadName if
    not; CatalogConflict if the family exists in another group.
    """
    check_family(name)
    check_group(group)
    family = session.scalar(select(Family).where(Family.name == name))
    if family is not None:
        if family.group != group:
            raise CatalogConflict(f"family {name!r} exists in group {family.group!r}, not {group!r}")
        return family
    family = Family(name=name, group=group)
    session.add(family)
    session.flush()
    return family
