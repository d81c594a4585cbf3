"""initial: every table, the 14 families, append-only events

Revision ID: 0001
Revises:
Create Date: 2026-12-12

Written from `alembic revision --autogenerate`, then: rounds and checkpoints refer to each
other, so rounds.checkpoint_id's foreign key is added once `checkpoints` exists (inline on
SQLite, which accepts a forward reference and cannot ALTER one in); the paper's families
are seeded; `events` gets triggers that refuse UPDATE and DELETE (SQLite, PostgreSQL).
Batch operations recreate a SQLite table: a later revision that batch-alters `events`
must re-create its triggers.
"""
from __future__ import annotations

from collections.abc import Sequence
from datetime import datetime, timezone

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | Sequence[str] | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

FAMILIES = {
    "crepe": "woven", "jacquard": "woven", "pile": "woven", "plain": "woven",
    "satin": "woven", "twill": "woven",
    "fleece": "knit", "french_terry": "knit", "interlock": "knit", "jersey": "knit",
    "milano": "knit", "pique": "knit", "rib": "knit",
    "leather": "leather",
}
ROUND_STATES = "'training', 'scoring', 'selecting', 'awaiting_labels', 'done', 'failed'"

SQLITE_TRIGGERS = [
    "CREATE TRIGGER events_no_update BEFORE UPDATE ON events "
    "BEGIN SELECT RAISE(ABORT, 'events are append-only: UPDATE refused'); END",
    "CREATE TRIGGER events_no_delete BEFORE DELETE ON events "
    "BEGIN SELECT RAISE(ABORT, 'events are append-only: DELETE refused'); END",
]
POSTGRESQL_TRIGGERS = [
    "CREATE FUNCTION events_append_only() RETURNS trigger LANGUAGE plpgsql AS $$ "
    "BEGIN RAISE EXCEPTION 'events are append-only: % refused', TG_OP; END $$",
    "CREATE TRIGGER events_append_only BEFORE UPDATE OR DELETE ON events "
    "FOR EACH ROW EXECUTE FUNCTION events_append_only()",
]


def _at(name: str, nullable: bool = False) -> sa.Column:
    return sa.Column(name, sa.DateTime(timezone=True), nullable=nullable)


def _fk(table: str, column: str, referred: str) -> sa.ForeignKeyConstraint:
    return sa.ForeignKeyConstraint([column], [f"{referred}.id"], name=op.f(f"fk_{table}_{column}_{referred}"))


def _create(table: str, *items, indexes: Sequence[str] = ()) -> None:
    """create_table with an integer primary key `id`, then one index per column in `indexes`."""
    op.create_table(table, sa.Column("id", sa.Integer(), nullable=False), *items,
                    sa.PrimaryKeyConstraint("id", name=op.f(f"pk_{table}")))
    for column in indexes:
        op.create_index(op.f(f"ix_{table}_{column}"), table, [column], unique=False)


def upgrade() -> None:
    dialect = op.get_context().dialect.name
    inline_fk = dialect == "sqlite"
    _create(
        "families",
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("group", sa.String(length=32), nullable=False),
        _at("created_at"),
        sa.UniqueConstraint("name", name=op.f("uq_families_name")),
    )
    _create(
        "materials",
        sa.Column("code", sa.String(length=200), nullable=False),
        sa.Column("family_id", sa.Integer(), nullable=False),
        sa.Column("split", sa.String(length=8), nullable=False),
        sa.Column("notes", sa.Text(), nullable=False),
        _at("created_at"),
        sa.CheckConstraint("split IN ('pool', 'test')", name=op.f("ck_materials_split")),
        _fk("materials", "family_id", "families"),
        sa.UniqueConstraint("code", name=op.f("uq_materials_code")),
        indexes=["family_id"],
    )
    _create(
        "scans",
        sa.Column("material_id", sa.Integer(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("filename", sa.Text(), nullable=False),
        sa.Column("width", sa.Integer(), nullable=False),
        sa.Column("height", sa.Integer(), nullable=False),
        sa.Column("channels", sa.Integer(), nullable=False),
        sa.Column("bit_depth", sa.Integer(), nullable=False),
        sa.Column("color_space", sa.String(length=16), nullable=False),
        sa.Column("ppi", sa.Float(), nullable=True),
        sa.Column("device", sa.Text(), nullable=True),
        _at("captured_at", nullable=True),
        _at("imported_at"),
        sa.CheckConstraint("color_space IN ('linear', 'srgb')", name=op.f("ck_scans_color_space")),
        sa.CheckConstraint("width > 0 AND height > 0 AND channels > 0 AND bit_depth > 0",
                           name=op.f("ck_scans_positive")),
        _fk("scans", "material_id", "materials"),
        sa.UniqueConstraint("material_id", "sha256", name=op.f("uq_scans_material_id_sha256")),
        indexes=["material_id", "sha256"],
    )
    _create(
        "measurements",
        sa.Column("material_id", sa.Integer(), nullable=False),
        sa.Column("normals_sha256", sa.String(length=64), nullable=False),
        sa.Column("roughness_sha256", sa.String(length=64), nullable=False),
        sa.Column("specular_sha256", sa.String(length=64), nullable=False),
        sa.Column("filename", sa.Text(), nullable=False),
        sa.Column("width", sa.Integer(), nullable=False),
        sa.Column("height", sa.Integer(), nullable=False),
        sa.Column("instrument", sa.Text(), nullable=True),
        _at("measured_at", nullable=True),
        _at("imported_at"),
        sa.CheckConstraint("width > 0 AND height > 0", name=op.f("ck_measurements_positive")),
        _fk("measurements", "material_id", "materials"),
        sa.UniqueConstraint("material_id", "normals_sha256", "roughness_sha256", "specular_sha256",
                            name=op.f("uq_measurements_maps")),
        indexes=["material_id"],
    )
    _create(
        "campaigns",
        sa.Column("name", sa.String(length=200), nullable=False),
        sa.Column("strategy", sa.String(length=64), nullable=False),
        sa.Column("budgets", sa.JSON(), nullable=False),
        sa.Column("preset", sa.String(length=64), nullable=False),
        sa.Column("steps", sa.Integer(), nullable=False),
        sa.Column("seed", sa.Integer(), nullable=False),
        sa.Column("warm_start", sa.Boolean(), nullable=False),
        sa.Column("settings", sa.JSON(), nullable=False),
        _at("created_at"),
        sa.Column("lease_holder", sa.String(length=200), nullable=True),
        _at("lease_acquired_at", nullable=True),
        _at("lease_expires_at", nullable=True),
        sa.UniqueConstraint("name", name=op.f("uq_campaigns_name")),
    )
    _create(
        "rounds",
        sa.Column("campaign_id", sa.Integer(), nullable=False),
        sa.Column("index", sa.Integer(), nullable=False),
        sa.Column("budget", sa.Float(), nullable=False),
        sa.Column("strategy", sa.String(length=64), nullable=False),
        sa.Column("state", sa.String(length=32), nullable=False),
        sa.Column("checkpoint_id", sa.Integer(), nullable=True),
        sa.Column("metrics", sa.JSON(), nullable=True),
        sa.Column("timings", sa.JSON(), nullable=True),
        _at("started_at"),
        _at("finished_at", nullable=True),
        sa.Column("error", sa.Text(), nullable=True),
        sa.CheckConstraint(f"state IN ({ROUND_STATES})", name=op.f("ck_rounds_state")),
        sa.CheckConstraint('"index" >= 0', name=op.f("ck_rounds_index")),
        sa.CheckConstraint("budget > 0 AND budget <= 100", name=op.f("ck_rounds_budget")),
        _fk("rounds", "campaign_id", "campaigns"),
        *([_fk("rounds", "checkpoint_id", "checkpoints")] if inline_fk else []),
        sa.UniqueConstraint("campaign_id", "index", name=op.f("uq_rounds_campaign_id_index")),
        indexes=["campaign_id", "checkpoint_id"],
    )
    _create(
        "checkpoints",
        sa.Column("campaign_id", sa.Integer(), nullable=True),
        sa.Column("round_id", sa.Integer(), nullable=True),
        sa.Column("path", sa.Text(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=True),
        sa.Column("preset", sa.String(length=64), nullable=False),
        sa.Column("step", sa.Integer(), nullable=False),
        sa.Column("config", sa.JSON(), nullable=False),
        _at("created_at"),
        sa.CheckConstraint("step >= 0", name=op.f("ck_checkpoints_step")),
        _fk("checkpoints", "campaign_id", "campaigns"),
        _fk("checkpoints", "round_id", "rounds"),
        indexes=["campaign_id", "round_id"],
    )
    if not inline_fk:
        op.create_foreign_key(op.f("fk_rounds_checkpoint_id_checkpoints"), "rounds", "checkpoints",
                              ["checkpoint_id"], ["id"])
    _create(
        "scores",
        sa.Column("round_id", sa.Integer(), nullable=False),
        sa.Column("scan_id", sa.Integer(), nullable=False),
        sa.Column("sigma_brdf", sa.Float(), nullable=False),
        sa.Column("sigma_normals", sa.Float(), nullable=False),
        sa.Column("sigma_rough", sa.Float(), nullable=False),
        sa.Column("sigma_spec", sa.Float(), nullable=False),
        sa.Column("map_sha256", sa.String(length=64), nullable=True),
        _at("created_at"),
        _fk("scores", "round_id", "rounds"),
        _fk("scores", "scan_id", "scans"),
        sa.UniqueConstraint("round_id", "scan_id", name=op.f("uq_scores_round_id_scan_id")),
        indexes=["scan_id"],
    )
    _create(
        "selections",
        sa.Column("round_id", sa.Integer(), nullable=False),
        sa.Column("material_id", sa.Integer(), nullable=False),
        sa.Column("rank", sa.Integer(), nullable=False),
        sa.Column("score", sa.Float(), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("status", sa.String(length=16), nullable=False),
        sa.Column("status_reason", sa.Text(), nullable=True),
        _at("updated_at"),
        sa.CheckConstraint("status IN ('requested', 'measured', 'skipped')",
                           name=op.f("ck_selections_status")),
        _fk("selections", "material_id", "materials"),
        _fk("selections", "round_id", "rounds"),
        sa.UniqueConstraint("round_id", "material_id", name=op.f("uq_selections_round_id_material_id")),
        indexes=["material_id"],
    )
    _create(
        "events",
        _at("at"),
        sa.Column("actor", sa.String(length=200), nullable=False),
        sa.Column("kind", sa.String(length=64), nullable=False),
        sa.Column("subject", sa.Text(), nullable=False),
        sa.Column("details", sa.JSON(), nullable=False),
        indexes=["at", "kind", "subject"],
    )
    for statement in {"sqlite": SQLITE_TRIGGERS, "postgresql": POSTGRESQL_TRIGGERS}.get(dialect, []):
        op.execute(statement)

    families = sa.table("families", sa.column("name", sa.String), sa.column("group", sa.String),
                        sa.column("created_at", sa.DateTime(timezone=True)))
    now = datetime.now(timezone.utc)
    if dialect == "sqlite":  # as catalog.models.UtcDateTime stores it there: naive UTC
        now = now.replace(tzinfo=None)
    op.bulk_insert(families, [{"name": n, "group": g, "created_at": now} for n, g in FAMILIES.items()])


def downgrade() -> None:
    dialect = op.get_context().dialect.name
    if dialect == "postgresql":
        op.execute("DROP TRIGGER events_append_only ON events")
        op.execute("DROP FUNCTION events_append_only()")
    for table in ("events", "selections", "scores"):
        op.drop_table(table)
    op.execute("UPDATE rounds SET checkpoint_id = NULL")  # break the rounds <-> checkpoints cycle
    if dialect != "sqlite":
        op.drop_constraint(op.f("fk_rounds_checkpoint_id_checkpoints"), "rounds", type_="foreignkey")
    for table in ("checkpoints", "rounds", "campaigns", "measurements", "scans", "materials", "families"):
        op.drop_table(table)
