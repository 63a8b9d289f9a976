"""A visit's frame exported as DICOM: ``GET /visits/{id}/streams/{s}/frames/{k}.dcm``.

The decoded frame of ``GET /visits/{id}/streams/{s}/frames/{k}`` (the same picture as its
PNG, RGB) as a VL Photographic Image object (:func:`file_server.dicom.vl_photographic`):
the patient's name, MRN, birth date and sex from the records, the study from the visit (its
start; the visit's physician as referring physician), one series per camera, the frame's
capture time as acquisition and content time. UIDs derive from the visit, camera and index,
so a frame exported twice is the same SOP instance.

**Plaintext by design**, as ``export.mp4``: one audit entry per export (``view: "export"``,
``format: "dicom"``, the stream and index) with the patient's id and the break-glass flag.
Access as every records route (:func:`file_server.api.records._visible`).

The router is included before the records router: ``frames/{k}.dcm`` would otherwise match
``frames/{k}`` and fail its integer validation.
"""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Request, Response
from sqlalchemy import select

from file_server.api.records import Camera, Index, VisitId, _decoded, _record
from file_server.dicom import DICOM_MEDIA_TYPE, StillSource, vl_photographic
from shared.api.deps import AuditDep, ClinicianDep, DbDep
from shared.api.problems import problem_responses
from shared.codec.composite import planes_image
from shared.db import AdministrativeGender, MediaFrame, Patient, User

router = APIRouter(tags=["records"], responses=problem_responses(401, 403, 404, 422))

_SEX = {
    AdministrativeGender.male: "M",
    AdministrativeGender.female: "F",
    AdministrativeGender.other: "O",
}


def _pn(*parts: str) -> str:
    """A DICOM person name: components joined by ``^``, each at most 64 characters."""
    return "^".join(p.replace("^", " ").replace("\\", " ")[:64] for p in parts)


def _physician(display_name: str) -> str:
    """``Family^Given`` of a display name (its last word the family name)."""
    given, _, family = display_name.strip().rpartition(" ")
    return _pn(family, given) if given else _pn(family, "")


@router.get(
    "/visits/{visit_id}/streams/{stream}/frames/{index}.dcm",
    response_class=Response,
    responses={
        200: {"content": {DICOM_MEDIA_TYPE: {}}, "description": "the frame as DICOM"},
        **problem_responses(409, 500),
    },
)
async def export_frame_dicom(
    request: Request,
    visit_id: VisitId,
    stream: Camera,
    index: Index,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
) -> Response:
    """The decoded frame as a DICOM VL Photographic Image (``application/dicom``), filed
    under the patient and the visit; a plaintext export, audited."""
    visit, flagged, reason, frame = await _decoded(
        request, db, principal, audit, visit_id, stream, index, "export"
    )
    patient = await db.get(Patient, visit.patient_id)
    physician = await db.get(User, visit.practitioner_id)
    unit_bytes = await db.scalar(
        select(MediaFrame.size_bytes).where(
            MediaFrame.encounter_id == visit.id,
            MediaFrame.stream == stream,
            MediaFrame.frame_index == index,
        )
    )
    assert patient is not None  # a visit's patient is a foreign key
    rows, cols = frame.planes[0].shape
    src = StillSource(
        rgb=planes_image(frame.planes, rgb=True),
        exact_everywhere=bool(frame.mask.all()),
        compression_ratio=rows * cols * 1.5 / max(1, unit_bytes or 1),
        patient_name=_pn(patient.family_name, patient.given_name),
        mrn=patient.identifier,
        birth_date=patient.birth_date,
        sex=_SEX.get(patient.gender, ""),
        visit_id=visit.id,
        visit_start=visit.period_start,
        practitioner=_physician(physician.display_name) if physician is not None else "",
        stream=stream,
        index=index,
        captured_at=frame.captured_at,
    )
    body = await asyncio.to_thread(vl_photographic, src)
    await _record(audit, visit, flagged, reason, view="export", format="dicom", stream=stream,
                  index=index)  # fmt: skip
    camera = stream.rsplit("-", 1)[1]
    return Response(
        body,
        media_type=DICOM_MEDIA_TYPE,
        headers={
            "Content-Disposition": (
                f'attachment; filename="visit-{visit.id}-camera-{camera}-frame-{index}.dcm"'
            ),
            "Cache-Control": "no-store",
            "X-Roi-Exact": "true" if frame.exact else "false",
        },
    )
