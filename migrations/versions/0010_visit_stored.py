"""visits: what the robot captured, and when the server held all of it (store and forward)

Revision ID: 0010
Revises: 0009
Create Date: 2026-12-23

``encounter`` gains ``frames_expected`` (JSON: the units per stream the robot says it
captured, from its ``end_visit``) and ``stored_at`` (UTC: when the server first held every
one of them, live or uploaded from the robot's spool; null until then). A physician who was
not watching live is notified of ``stored_at`` (``GET /stored-visits``). Both nullable:
existing visits keep null.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0010"
down_revision: str | None = "0009"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column(
        "encounter",
        sa.Column(
            "frames_expected",
            sa.JSON(),
            nullable=True,
            comment="units per stream the robot captured (its end_visit)",
        ),
    )
    op.add_column(
        "encounter",
        sa.Column(
            "stored_at",
            sa.DateTime(timezone=True),
            nullable=True,
            comment="UTC: every captured unit held by the server",
        ),
    )
    op.create_index("ix_encounter_stored_at", "encounter", ["stored_at"])


def downgrade() -> None:
    op.drop_index("ix_encounter_stored_at", table_name="encounter")
    for column in ("stored_at", "frames_expected"):
        op.execute(f"ALTER TABLE encounter DROP COLUMN {column}")
