"""settings: where the store and the runs folder are, recorded at `umat-al init`

Revision ID: 0002
Revises: 0001
Create Date: 2027-01-10

An empty table: `init` (catalog.db.init_catalog) writes the rows in the transaction that
upgrades, so a catalog upgraded from 0001 records the folders it used until then (the
defaults, or --store).  A catalog at 0002 without the rows uses the defaults.
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0002"
down_revision: str | Sequence[str] | None = "0001"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "settings",
        sa.Column("name", sa.String(length=64), nullable=False),
        sa.Column("value", sa.Text(), nullable=False),
        sa.PrimaryKeyConstraint("name", name=op.f("pk_settings")),
    )


def downgrade() -> None:
    op.drop_table("settings")
