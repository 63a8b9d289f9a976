"""visits: the bedside confirmation of the patient (how, by which nurse, when)

Revision ID: 0006
Revises: 0005
Create Date: 2026-12-17

Three nullable columns on ``encounter``; existing visits keep null (they were not confirmed
through the robot). SQLite adds the nurse's foreign key in the column definition itself
(``ALTER TABLE ... ADD COLUMN ... REFERENCES``), so ``encounter``, which other tables
reference, is never rebuilt; its downgrade drops the columns in place (SQLite >= 3.35).
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0006"
down_revision: str | None = "0005"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

FK_NAME = "fk_encounter_bedside_confirmed_by_user_account"


def upgrade() -> None:
    op.add_column(
        "encounter",
        sa.Column(
            "bedside_method",
            sa.String(length=8),
            nullable=True,
            comment="patient confirmed at the bedside by: qr, screen or none",
        ),
    )
    op.add_column(
        "encounter",
        sa.Column("bedside_confirmed_at", sa.DateTime(timezone=True), nullable=True, comment="UTC"),
    )
    if op.get_bind().dialect.name == "sqlite":
        op.execute(
            "ALTER TABLE encounter ADD COLUMN bedside_confirmed_by CHAR(32) "
            f"CONSTRAINT {FK_NAME} REFERENCES user_account (id)"
        )
        return
    op.add_column(
        "encounter",
        sa.Column(
            "bedside_confirmed_by",
            sa.Uuid(),
            nullable=True,
            comment="the booking's nurse who confirmed",
        ),
    )
    op.create_foreign_key(FK_NAME, "encounter", "user_account", ["bedside_confirmed_by"], ["id"])


def downgrade() -> None:
    if op.get_bind().dialect.name != "sqlite":
        op.drop_constraint(FK_NAME, "encounter", type_="foreignkey")
    for column in ("bedside_confirmed_by", "bedside_confirmed_at", "bedside_method"):
        op.execute(f"ALTER TABLE encounter DROP COLUMN {column}")
