"""score embedding: each scored scan's embedding, for the strategies that rank in embedding space

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-22

A nullable JSON column (a list of floats: the round model's `Generator.embed` of the scan).
Rows scored before this revision keep NULL; the strategies that need an embedding fall back to
σ_BRDF order for such a round and say so in every reason.
"""
from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | Sequence[str] | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column("scores", sa.Column("embedding", sa.JSON(), nullable=True))


def downgrade() -> None:
    with op.batch_alter_table("scores") as batch:
        batch.drop_column("embedding")
