"""unscheduled encounters: the on-call roster, unknown patients and their merge tombstones

Revision ID: 0011
Revises: 0010
Create Date: 2026-12-24

``on_call_shift`` holds who is on call when (a physician or a nurse, a half-open period):
an unscheduled encounter of a mobile unit goes to the physician on call then. ``patient``
gains ``unknown`` (registered unidentified at such an encounter; existing patients: false),
``merged_into_id`` (the real record an unknown one was merged into: the tombstone's pointer)
and ``merged_at``. As in 0006, SQLite adds the self-reference in the column definition, so
``patient``, which most tables reference, is never rebuilt.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0011"
down_revision: str | None = "0010"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

FK_NAME = "fk_patient_merged_into_id_patient"


def upgrade() -> None:
    op.create_table(
        "on_call_shift",
        sa.Column("user_id", sa.Uuid(), nullable=False),
        sa.Column("starts_at", sa.DateTime(timezone=True), nullable=False, comment="UTC"),
        sa.Column("ends_at", sa.DateTime(timezone=True), nullable=False, comment="UTC, exclusive"),
        sa.Column("created_by_id", sa.Uuid(), nullable=True, comment="the admin who set it"),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.CheckConstraint("ends_at > starts_at", name=op.f("ck_on_call_shift_ends_after_start")),
        sa.ForeignKeyConstraint(
            ["created_by_id"],
            ["user_account.id"],
            name=op.f("fk_on_call_shift_created_by_id_user_account"),
        ),
        sa.ForeignKeyConstraint(
            ["user_id"], ["user_account.id"], name=op.f("fk_on_call_shift_user_id_user_account")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_on_call_shift")),
    )
    op.create_index("ix_on_call_shift_time", "on_call_shift", ["starts_at", "ends_at"])
    op.create_index(op.f("ix_on_call_shift_user_id"), "on_call_shift", ["user_id"])
    op.add_column(
        "patient",
        sa.Column(
            "unknown",
            sa.Boolean(),
            nullable=False,
            server_default=sa.false(),
            comment="registered unidentified at an unscheduled encounter (identifier unknown-...)",
        ),
    )
    op.add_column(
        "patient", sa.Column("merged_at", sa.DateTime(timezone=True), nullable=True, comment="UTC")
    )
    if op.get_bind().dialect.name == "sqlite":
        op.execute(
            "ALTER TABLE patient ADD COLUMN merged_into_id CHAR(32) "
            f"CONSTRAINT {FK_NAME} REFERENCES patient (id)"
        )
        return
    op.add_column(
        "patient",
        sa.Column(
            "merged_into_id",
            sa.Uuid(),
            nullable=True,
            comment="tombstone: the record this one was merged into",
        ),
    )
    op.create_foreign_key(FK_NAME, "patient", "patient", ["merged_into_id"], ["id"])


def downgrade() -> None:
    if op.get_bind().dialect.name != "sqlite":
        op.drop_constraint(FK_NAME, "patient", type_="foreignkey")
    for column in ("merged_into_id", "merged_at", "unknown"):
        op.execute(f"ALTER TABLE patient DROP COLUMN {column}")
    op.drop_index(op.f("ix_on_call_shift_user_id"), table_name="on_call_shift")
    op.drop_index("ix_on_call_shift_time", table_name="on_call_shift")
    op.drop_table("on_call_shift")
