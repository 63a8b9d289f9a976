"""column types: two measurement columns as the models declare them (double precision)

Revision ID: 0008
Revises: 0007
Create Date: 2026-12-23

``wound_measurement.periwound_delta_a`` (0003) and ``distance_measurement.spread_mm``
(0007) were added as ``FLOAT``; the models declare ``float`` columns as ``DOUBLE``, as
0001 created every other measurement column. On PostgreSQL both are ``double precision``
already (nothing to do); on SQLite the declared type changes (both REAL affinity: the values
are kept as they are). Found by comparing models and migrations with ``compare_type``.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0008"
down_revision: str | None = "0007"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

COLUMNS = (
    ("wound_measurement", "periwound_delta_a"),
    ("distance_measurement", "spread_mm"),
)


def _retype(to: sa.types.TypeEngine[float], was: sa.types.TypeEngine[float]) -> None:
    if op.get_bind().dialect.name != "sqlite":
        return
    for table, column in COLUMNS:
        with op.batch_alter_table(table, schema=None) as batch_op:
            batch_op.alter_column(column, type_=to, existing_type=was, existing_nullable=True)


def upgrade() -> None:
    _retype(sa.Double(), sa.Float())


def downgrade() -> None:
    _retype(sa.Float(), sa.Double())
