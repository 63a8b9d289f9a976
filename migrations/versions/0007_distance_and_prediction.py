"""measurements: the distance estimator and its spread; the healing prediction per visit

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-17

``distance_measurement`` gains ``estimator`` (law-of-sines, closest-approach or
least-squares) and ``spread_mm`` (the largest difference between the estimators on the same
spots, the consistency check); ``wound_measurement`` gains ``prediction`` (JSON: the healing
fit from the patient's visits up to this measurement, stored when it is recorded so the
prediction's history can be plotted). All nullable: existing rows keep null.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0007"
down_revision: str | None = "0006"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


def upgrade() -> None:
    op.add_column(
        "distance_measurement",
        sa.Column(
            "estimator",
            sa.String(length=32),
            nullable=True,
            comment="law-of-sines, closest-approach or least-squares",
        ),
    )
    op.add_column(
        "distance_measurement",
        sa.Column(
            "spread_mm",
            sa.Float(),
            nullable=True,
            comment="largest difference between the estimators, mm",
        ),
    )
    op.add_column(
        "wound_measurement",
        sa.Column(
            "prediction",
            sa.JSON(),
            nullable=True,
            comment="healing fit from the visits up to this one",
        ),
    )


def downgrade() -> None:
    for table, column in (
        ("wound_measurement", "prediction"),
        ("distance_measurement", "spread_mm"),
        ("distance_measurement", "estimator"),
    ):
        op.execute(f"ALTER TABLE {table} DROP COLUMN {column}")
