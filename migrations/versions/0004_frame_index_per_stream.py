"""media frames: stream, visit, SHA-256 and arrival path per frame; stored once per stream

Revision ID: 0004
Revises: 0003
Create Date: 2026-12-17

``media_frame`` was never filled before the file server existed, so the new columns are
added NOT NULL without a back-fill.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0004"
down_revision: str | None = "0003"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    with op.batch_alter_table("media_frame", schema=None) as batch_op:
        batch_op.add_column(sa.Column("encounter_id", sa.Uuid(), nullable=False))
        batch_op.add_column(
            sa.Column(
                "stream",
                sa.String(length=32),
                nullable=False,
                comment="camera-1 .. camera-4, audio, sensors",
            )
        )
        batch_op.add_column(
            sa.Column("sha256", sa.String(length=64), nullable=False, comment="of the access unit")
        )
        batch_op.add_column(
            sa.Column(
                "live",
                sa.Boolean(),
                nullable=False,
                comment="arrived over RTP in time (else uploaded from the robot's spool)",
            )
        )
        batch_op.alter_column(
            "frame_index", existing_type=sa.Integer(), comment="source frame index"
        )
        batch_op.alter_column(
            "captured_at",
            existing_type=sa.DateTime(timezone=True),
            comment="robot capture time, server clock",
        )
        batch_op.create_index(batch_op.f("ix_media_frame_encounter_id"), ["encounter_id"])
        batch_op.create_unique_constraint(
            batch_op.f("uq_media_frame_encounter_id"), ["encounter_id", "stream", "frame_index"]
        )
        batch_op.create_foreign_key(
            batch_op.f("fk_media_frame_encounter_id_encounter"),
            "encounter",
            ["encounter_id"],
            ["id"],
        )


def downgrade() -> None:
    with op.batch_alter_table("media_frame", schema=None) as batch_op:
        batch_op.drop_constraint(
            batch_op.f("fk_media_frame_encounter_id_encounter"), type_="foreignkey"
        )
        batch_op.drop_constraint(batch_op.f("uq_media_frame_encounter_id"), type_="unique")
        batch_op.drop_index(batch_op.f("ix_media_frame_encounter_id"))
        batch_op.drop_column("live")
        batch_op.drop_column("sha256")
        batch_op.drop_column("stream")
        batch_op.drop_column("encounter_id")
