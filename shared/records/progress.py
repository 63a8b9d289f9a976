"""A patient's stored wound measurements as :mod:`shared.wound.history` reads them.

Thin database access for the wound-progress route and for the prediction stored with each
wound measurement (:func:`stored_prediction`); the numbers come from the pure functions of
:mod:`shared.wound.history`.
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import ColumnElement, select
from sqlalchemy.ext.asyncio import AsyncSession

from shared.db import Encounter, WoundMeasurement
from shared.wound.history import VisitWound, latest_per_visit, prediction, region_totals


def _aware(at: datetime) -> datetime:
    return at if at.tzinfo else at.replace(tzinfo=UTC)


def visit_wound(row: WoundMeasurement) -> VisitWound:
    """The series' view of one stored row."""
    area, volume = region_totals(row.infected_regions)
    return VisitWound(
        visit=str(row.encounter_id),
        measured_at=_aware(row.measured_at),
        area_mm2=float(row.area_mm2),
        infected_area_mm2=area,
        infected_volume_mm3=volume,
        infection_grade=row.infection_grade,
    )


async def patient_rows(
    db: AsyncSession,
    patient_id: uuid.UUID,
    *,
    visible: ColumnElement[bool] | None = None,
    until: datetime | None = None,
) -> list[WoundMeasurement]:
    """The patient's wound measurements in time order (of visits ``visible`` selects, and
    measured at or before ``until``)."""
    query = (
        select(WoundMeasurement)
        .join(Encounter, Encounter.id == WoundMeasurement.encounter_id)
        .where(Encounter.patient_id == patient_id)
        .order_by(WoundMeasurement.measured_at, WoundMeasurement.id)
    )
    if visible is not None:
        query = query.where(visible)
    if until is not None:
        query = query.where(WoundMeasurement.measured_at <= until)
    return list((await db.scalars(query)).all())


async def stored_prediction(
    db: AsyncSession, patient_id: uuid.UUID, row: WoundMeasurement
) -> dict[str, Any] | None:
    """The prediction to store with ``row`` (flushed): the fit of
    :func:`shared.wound.history.prediction` over the patient's visits up to its measurement,
    each visit's latest measurement as the series chooses it (``row``, unless its visit holds
    another measured at the same moment that comes later in the records' order)."""
    rows = await patient_rows(db, patient_id, until=row.measured_at)
    return prediction(latest_per_visit(visit_wound(r) for r in rows))
