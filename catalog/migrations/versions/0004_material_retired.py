"""material retired: when and why a curator retired a material (`umat-al material retire`)

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-22

Two nullable columns; every material there before this revision is in use (NULL).  A retired
material leaves every campaign's pool from the next round on; its rows stay.
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | Sequence[str] | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("materials", sa.Column("retired_at", sa.DateTime(timezone=True), nullable=True))
    op.add_column("materials", sa.Column("retired_reason", sa.Text(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("materials") as batch:
        batch.drop_column("retired_reason")
        batch.drop_column("retired_at")
