"""wound measurements: periwound erythema and graded infected regions

Revision ID: 0003
Revises: 0002
Create Date: 2026-12-15
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0003"
down_revision: str | None = "0002"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("wound_measurement", schema=None) as batch_op:
        batch_op.add_column(
            sa.Column(
                "periwound_delta_a",
                sa.Float(),
                nullable=True,
                comment="periwound erythema: ring a* minus far-skin a* (CIELAB)",
            )
        )
        batch_op.add_column(
            sa.Column(
                "infected_regions",
                sa.JSON(),
                nullable=True,
                comment="graded red regions around the wound",
            )
        )


def downgrade() -> None:
    with op.batch_alter_table("wound_measurement", schema=None) as batch_op:
        batch_op.drop_column("infected_regions")
        batch_op.drop_column("periwound_delta_a")
