"""Measurements a robot sends with its visit: validated like the records API, stored once.

A measurement carries the robot's ``record_id``; the row's id is derived from the visit and
that id (UUID v5), so a measurement sent again after a reconnect is recognised, not doubled.
"""

from __future__ import annotations

import uuid
from collections.abc import Callable
from typing import Any

from pydantic import ValidationError
from sqlalchemy import select

from file_server.context import ServerContext
from file_server.ingest import IngestRefused, VisitState
from shared.db import DistanceMeasurement, SensorReading, WoundMeasurement
from shared.db.audit import AuditAction, AuditOutcome, append_audit
from shared.protocol import control as msg
from shared.records.bodies import (
    SENSOR_UNITS,
    DistanceCreate,
    SensorBatch,
    WoundMeasurementCreate,
    region_rows,
)
from shared.records.progress import stored_prediction

RECORD_NAMESPACE = uuid.UUID("6f1d3c2e-8a57-4b3e-9d61-0c2a7e5b9f40")
Entry = Callable[..., dict[str, Any]]


def record_uuid(visit_id: uuid.UUID, record_id: str) -> uuid.UUID:
    """The stable row id of a robot's record within a visit."""
    return uuid.uuid5(RECORD_NAMESPACE, f"{visit_id}/{record_id}")


def _validate(model: Any, body: dict[str, Any]) -> Any:
    try:
        return model.model_validate(body)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first["loc"]) or "body"
        raise IngestRefused("invalid", f"measurement {where}: {first['msg']}") from None


async def store_measurement(
    ctx: ServerContext, state: VisitState, entry: Entry, m: msg.Measurement, offset: float
) -> dict[str, Any]:
    """Validate and store one measurement; returns ``{"stored": bool}`` (False: known)."""
    row_id = record_uuid(state.visit_id, m.record_id)
    rows: list[Any] = []
    entity = {"distance": "DistanceMeasurement", "wound": "WoundMeasurement",
              "sensors": "Observation", "roi": "Media"}[m.kind]  # fmt: skip
    if m.kind == "distance":
        d = _validate(DistanceCreate, m.body)
        lo, hi = d.interval_mm if d.interval_mm else (None, None)
        rows.append(DistanceMeasurement(
            id=row_id, encounter_id=state.visit_id, measured_at=d.measured_at,
            distance_mm=d.distance_mm, interval_low_mm=lo, interval_high_mm=hi,
            confidence=d.confidence, method=d.method, per_camera_mm=d.per_camera_mm,
            estimator=d.estimator, spread_mm=d.spread_mm))  # fmt: skip
    elif m.kind == "wound":
        w = _validate(WoundMeasurementCreate, m.body)
        data = w.model_dump()
        data["infected_regions"] = region_rows(w.infected_regions)
        rows.append(WoundMeasurement(id=row_id, encounter_id=state.visit_id, **data))
    elif m.kind == "sensors":
        batch = _validate(SensorBatch, m.body)
        for r in batch.readings:
            if r.unit != SENSOR_UNITS[r.code]:
                raise IngestRefused(
                    "invalid", f"{r.code} is in {SENSOR_UNITS[r.code]} (UCUM), not {r.unit!r}"
                )
            rows.append(SensorReading(
                patient_id=state.patient_id, encounter_id=state.visit_id,
                measured_at=r.measured_at, code=r.code, value=r.value, unit=r.unit,
                source=r.source))  # fmt: skip
    async with ctx.sessions() as db:
        if m.kind == "sensors":
            known = await db.scalar(
                select(SensorReading.id)
                .where(
                    SensorReading.encounter_id == state.visit_id,
                    SensorReading.measured_at == rows[0].measured_at,
                    SensorReading.code == rows[0].code,
                )
                .limit(1)
            )
        elif rows:
            known = await db.get(type(rows[0]), row_id)
        else:
            known = None
        if known is not None:
            return {"stored": False}
        db.add_all(rows)
        await db.flush()
        if m.kind == "wound":
            rows[0].prediction = await stored_prediction(db, state.patient_id, rows[0])
            await db.flush()
        await append_audit(db, ctx.keys.audit_key, **entry(
            AuditAction.create, entity, row_id, state.patient_id, AuditOutcome.success,
            {"kind": m.kind, "records": len(rows)}))  # fmt: skip
        await db.commit()
    return {"stored": True}
