"""radiology: the DICOM instances imported for a patient (``radiology_instance``)

Revision ID: 0009
Revises: 0008
Create Date: 2026-12-23

One new table; nothing existing changes. Each row names a DICOM Part-10 file kept sealed in
the blob store (``storage_key``, the plaintext's ``sha256``) with the identifiers a search
by study and series needs. ``sop_uid`` is unique: a SOP instance belongs to one patient.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0009"
down_revision: str | None = "0008"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.create_table(
        "radiology_instance",
        sa.Column("patient_id", sa.Uuid(), nullable=False),
        sa.Column(
            "study_uid",
            sa.String(length=64),
            nullable=False,
            comment="StudyInstanceUID (0020,000D)",
        ),
        sa.Column(
            "series_uid",
            sa.String(length=64),
            nullable=False,
            comment="SeriesInstanceUID (0020,000E)",
        ),
        sa.Column(
            "sop_uid", sa.String(length=64), nullable=False, comment="SOPInstanceUID (0008,0018)"
        ),
        sa.Column(
            "sop_class_uid", sa.String(length=64), nullable=False, comment="SOPClassUID (0008,0016)"
        ),
        sa.Column(
            "transfer_syntax_uid", sa.String(length=64), nullable=False, comment="(0002,0010)"
        ),
        sa.Column("modality", sa.String(length=16), nullable=True, comment="e.g. CR, CT, MR, US"),
        sa.Column("study_date", sa.String(length=8), nullable=True, comment="StudyDate, YYYYMMDD"),
        sa.Column("study_description", sa.String(length=64), nullable=True),
        sa.Column("series_number", sa.Integer(), nullable=True),
        sa.Column("instance_number", sa.Integer(), nullable=True),
        sa.Column("storage_key", sa.String(length=512), nullable=False),
        sa.Column("size_bytes", sa.BigInteger(), nullable=False),
        sa.Column(
            "sha256", sa.String(length=64), nullable=False, comment="of the file as uploaded"
        ),
        sa.Column("uploaded_by_id", sa.Uuid(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.ForeignKeyConstraint(
            ["patient_id"], ["patient.id"], name=op.f("fk_radiology_instance_patient_id_patient")
        ),
        sa.ForeignKeyConstraint(
            ["uploaded_by_id"],
            ["user_account.id"],
            name=op.f("fk_radiology_instance_uploaded_by_id_user_account"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_radiology_instance")),
        sa.UniqueConstraint("sop_uid", name=op.f("uq_radiology_instance_sop_uid")),
        sa.UniqueConstraint("storage_key", name=op.f("uq_radiology_instance_storage_key")),
    )
    with op.batch_alter_table("radiology_instance", schema=None) as batch_op:
        batch_op.create_index(
            "ix_radiology_instance_patient_study", ["patient_id", "study_uid"], unique=False
        )


def downgrade() -> None:
    with op.batch_alter_table("radiology_instance", schema=None) as batch_op:
        batch_op.drop_index("ix_radiology_instance_patient_study")
    op.drop_table("radiology_instance")
