"""visit comments: an append-only history of versions (author, time, break-glass)

Revision ID: 0005
Revises: 0004
Create Date: 2026-12-17

``encounter.comments`` was one overwritable column: under break-glass another physician
could replace or null a visit's notes and nothing kept them. Each version is now a row of
``encounter_comment`` that triggers keep from being changed or deleted; the visit's
``comments`` is its newest version. Existing comments become version 1, written by the
visit's physician at the visit's last change; the downgrade puts the newest version back.
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0005"
down_revision: str | None = "0004"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

APPEND_ONLY_MESSAGE = "encounter_comment is append-only"

_encounter = sa.table(
    "encounter",
    sa.column("id", sa.Uuid()),
    sa.column("practitioner_id", sa.Uuid()),
    sa.column("updated_at", sa.DateTime(timezone=True)),
    sa.column("comments", sa.Text()),
)


def upgrade() -> None:
    comment = op.create_table(
        "encounter_comment",
        sa.Column("encounter_id", sa.Uuid(), nullable=False),
        sa.Column("version", sa.Integer(), nullable=False, comment="1, 2, ... per visit"),
        sa.Column("author_id", sa.Uuid(), nullable=False),
        sa.Column("written_at", sa.DateTime(timezone=True), nullable=False, comment="UTC"),
        sa.Column("body", sa.Text(), nullable=False, comment="the physician's notes (PHI)"),
        sa.Column(
            "break_glass", sa.Boolean(), nullable=False, comment="written under an emergency grant"
        ),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.ForeignKeyConstraint(
            ["author_id"],
            ["user_account.id"],
            name=op.f("fk_encounter_comment_author_id_user_account"),
        ),
        sa.ForeignKeyConstraint(
            ["encounter_id"],
            ["encounter.id"],
            name=op.f("fk_encounter_comment_encounter_id_encounter"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_encounter_comment")),
        sa.UniqueConstraint(
            "encounter_id", "version", name=op.f("uq_encounter_comment_encounter_id")
        ),
    )
    old = _encounter.c
    rows = (
        op.get_bind()
        .execute(
            sa.select(old.id, old.practitioner_id, old.updated_at, old.comments).where(
                old.comments.is_not(None)
            )
        )
        .all()
    )
    if rows:
        op.bulk_insert(
            comment,
            [
                {
                    "id": uuid.uuid4(),
                    "encounter_id": visit_id,
                    "version": 1,
                    "author_id": practitioner_id,
                    "written_at": updated_at,
                    "body": text,
                    "break_glass": False,
                }
                for visit_id, practitioner_id, updated_at, text in rows
            ],
        )
    # A plain column: both backends drop it in place (SQLite >= 3.35), no table rebuild.
    op.execute("ALTER TABLE encounter DROP COLUMN comments")
    if op.get_bind().dialect.name == "postgresql":
        op.execute(
            "CREATE FUNCTION encounter_comment_append_only() RETURNS trigger "
            "LANGUAGE plpgsql AS $$ "
            f"BEGIN RAISE EXCEPTION '{APPEND_ONLY_MESSAGE}' USING ERRCODE = '42501'; END $$"
        )
        op.execute(
            "CREATE TRIGGER encounter_comment_no_change BEFORE UPDATE OR DELETE "
            "ON encounter_comment FOR EACH ROW EXECUTE FUNCTION encounter_comment_append_only()"
        )
        op.execute(
            "CREATE TRIGGER encounter_comment_no_truncate BEFORE TRUNCATE ON encounter_comment "
            "FOR EACH STATEMENT EXECUTE FUNCTION encounter_comment_append_only()"
        )
    else:
        for verb in ("UPDATE", "DELETE"):
            op.execute(
                f"CREATE TRIGGER encounter_comment_no_{verb.lower()} BEFORE {verb} "
                f"ON encounter_comment BEGIN SELECT RAISE(ABORT, '{APPEND_ONLY_MESSAGE}'); END"
            )


def downgrade() -> None:
    op.add_column(
        "encounter",
        sa.Column("comments", sa.Text(), nullable=True, comment="the physician's notes (PHI)"),
    )
    op.execute(
        "UPDATE encounter SET comments = (SELECT c.body FROM encounter_comment c "
        "WHERE c.encounter_id = encounter.id ORDER BY c.version DESC LIMIT 1)"
    )
    if op.get_bind().dialect.name == "postgresql":
        op.execute("DROP TRIGGER IF EXISTS encounter_comment_no_truncate ON encounter_comment")
        op.execute("DROP TRIGGER IF EXISTS encounter_comment_no_change ON encounter_comment")
        op.execute("DROP FUNCTION IF EXISTS encounter_comment_append_only()")
    else:
        op.execute("DROP TRIGGER IF EXISTS encounter_comment_no_update")
        op.execute("DROP TRIGGER IF EXISTS encounter_comment_no_delete")
    op.drop_table("encounter_comment")
