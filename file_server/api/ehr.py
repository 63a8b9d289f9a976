"""For the hospital's EHR: ``GET /visits/{id}/fhir``, the visit as a FHIR R4 Bundle.

The Encounter, its measurements and sensor readings as Observations with UCUM units, a
Media per camera stream (pointing at its MP4 export) and a DocumentReference for the
manifest (:mod:`file_server.fhir`), as ``application/fhir+json``. Access as every
records route; one audit entry (``view: "fhir"``) with the patient's id.
"""

from __future__ import annotations

import json

from fastapi import APIRouter, Request, Response
from sqlalchemy import select

from file_server.api.records import VisitId, _record, _visible, visit_view
from file_server.fhir import visit_bundle
from shared.api.deps import AuditDep, ClinicianDep, DbDep
from shared.api.problems import problem_responses
from shared.db import Patient

router = APIRouter(tags=["records"], responses=problem_responses(401, 403, 404, 422))

FHIR_JSON = "application/fhir+json"


@router.get(
    "/visits/{visit_id}/fhir",
    response_class=Response,
    responses={200: {"content": {FHIR_JSON: {}}, "description": "a FHIR R4 Bundle"}},
)
async def read_fhir(
    request: Request, visit_id: VisitId, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> Response:
    """The visit as a FHIR R4 ``collection`` Bundle (Encounter, Observations with UCUM
    units, Media per camera stream, DocumentReference of the manifest)."""
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    view = (await visit_view(db, principal, visit, flagged)).model_dump(mode="json")
    mrn = await db.scalar(select(Patient.identifier).where(Patient.id == visit.patient_id))
    bundle = visit_bundle(view, str(request.base_url).rstrip("/"), mrn=mrn)
    await _record(audit, visit, flagged, reason, view="fhir", entries=len(bundle["entry"]))
    return Response(json.dumps(bundle), media_type=FHIR_JSON, headers={"Cache-Control": "no-store"})
