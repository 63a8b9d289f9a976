"""``GET /patients/{id}/wound-progress``: a patient's wound across visits, from the records.

The series of :func:`shared.wound.history.series` over the patient's stored wound
measurements (each visit's latest): per visit the wound area, infected area and volume and
infection grade, the change from the previous visit (absolute, relative, PAR since the
first, improvement / stable / regression) and the healing prediction as of that visit
(recomputed from the records, beside the one stored with the measurement when it was
recorded: ``stored_prediction``), and ``current``, the latest visit's prediction.

Care team only: physicians on the patient's care team (or under a live break-glass grant,
flagged in the audit trail) and the nurses who escort the patient; anyone else 403 (admins
and robots by role), audited as denied under the patient; an unknown patient 404. A nurse
sees the visits she escorted. Every answer is audited (entity ``WoundMeasurement``, ``view:
"wound-progress"``) with the patient's id.
"""

from __future__ import annotations

import uuid
from typing import Annotated, Any

from fastapi import APIRouter, Path

from shared.api.access import check_patient, visit_filter
from shared.api.deps import AuditDep, ClinicianDep, DbDep
from shared.api.problems import problem_responses
from shared.db import Patient
from shared.db.audit import AuditAction
from shared.errors import NotFoundError
from shared.records.progress import patient_rows, visit_wound
from shared.wound.history import series

router = APIRouter(tags=["records"], responses=problem_responses(401, 403, 404, 422))

PatientId = Annotated[uuid.UUID, Path(description="the patient id")]


@router.get("/patients/{patient_id}/wound-progress")
async def wound_progress(
    patient_id: PatientId, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> dict[str, Any]:
    """``{"patient", "series": [{"visit", "measured_at", "day", "area_mm2",
    "infected_area_mm2", "infected_volume_mm3", "infection_grade", "change", "prediction",
    "stored_prediction"}], "current"}`` (mm^2, mm^3, days, %)."""
    grant = await check_patient(db, audit, principal, patient_id, entity_type="WoundMeasurement")
    if await db.get(Patient, patient_id) is None:
        raise NotFoundError("no such patient")
    rows = await patient_rows(
        db, patient_id, visible=None if grant.break_glass else visit_filter(principal)
    )
    entries = series(visit_wound(r) for r in rows)
    stored = {str(r.encounter_id): r.prediction for r in rows}  # time order: the latest wins
    for entry in entries:
        entry["stored_prediction"] = stored.get(entry["visit"])
    await audit.record(
        AuditAction.read,
        "WoundMeasurement",
        None,
        patient_id=patient_id,
        break_glass=grant.break_glass,
        reason=grant.reason,
        detail={"view": "wound-progress", "visits": len(entries)},
    )
    await audit.commit()
    return {
        "patient": str(patient_id),
        "series": entries,
        "current": entries[-1]["prediction"] if entries else None,
    }
