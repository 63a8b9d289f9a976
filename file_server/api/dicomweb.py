"""STOW-RS (DICOMweb store) for hospital PACS tools: ``POST /studies``.

The body is ``multipart/related; type="application/dicom"`` (PS3.18 10.5), one DICOM
Part-10 file per part. Each part is checked as ``POST /patients/{id}/radiology`` checks a
file (:func:`file_server.dicom.parse_instance`) and filed under the patient whose MRN is
its ``PatientID``, if the caller is on that patient's care team
(:func:`shared.api.access.check_patient`; a refusal is audited as denied under the
patient). The answer is the DICOM JSON of PS3.18 10.5.3: ``RetrieveURL`` and
``ReferencedSOPSequence`` of the stored instances (each with its ``RetrieveURL``, the
patient route), ``FailedSOPSequence`` of the refused ones with a ``FailureReason``
(``0xC000`` cannot understand: not DICOM, invalid, no such patient or not the caller's;
``0x0111`` a SOP instance stored already with other content); 200 when every part was
stored, 202 when some were, 409 when none was. A body that is not ``multipart/related`` is
415; one over the import's size limit 413. Parts are stored one at a time, each committed
with its audit entry, so a refused part never undoes another.
"""

from __future__ import annotations

import asyncio
import re
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse
from sqlalchemy import select

from file_server.api import radiology
from file_server.api.records import _ctx
from file_server.dicom import DICOM_MEDIA_TYPE, ParsedInstance, parse_instance
from shared.api.access import check_patient
from shared.api.deps import AuditDep, ClinicianDep, DbDep
from shared.api.problems import problem_responses
from shared.db import Patient
from shared.db.audit import AuditAction
from shared.errors import AccessDenied, ConflictError, RecordError

router = APIRouter(tags=["radiology"], responses=problem_responses(401, 403, 413, 415))

#: The DICOM JSON media type of the answer.
DICOM_JSON = "application/dicom+json"
#: PS3.18 failure reasons.
CANNOT_UNDERSTAND = 0xC000
DUPLICATE_SOP = 0x0111

_BOUNDARY = re.compile(r'boundary=(?:"([^"]{1,70})"|([^\s;]{1,70}))', re.IGNORECASE)


class UnsupportedMediaType(RecordError):
    """The store request's body is not ``multipart/related`` DICOM."""

    status = 415
    title = "Unsupported media type"
    slug = "unsupported-media-type"


def split_related(body: bytes, content_type: str) -> list[tuple[str, bytes]]:
    """The parts of a ``multipart/related`` body: (content type, bytes) each.

    Parameters
    ----------
    body : bytes
        The request body.
    content_type : str
        Its ``Content-Type`` header (the boundary is read from it).

    Returns
    -------
    list of (str, bytes)
        Each part's lower-cased media type (``""`` if it has none) and content.

    Raises
    ------
    UnsupportedMediaType
        Not ``multipart/related``, no boundary, or no closing delimiter.
    """
    if not content_type.lower().startswith("multipart/related"):
        raise UnsupportedMediaType('a STOW-RS body is multipart/related; type="application/dicom"')
    found = _BOUNDARY.search(content_type)
    if found is None:
        raise UnsupportedMediaType("the multipart/related body has no boundary")
    delimiter = b"\r\n--" + (found.group(1) or found.group(2)).encode("latin-1")
    pieces = (b"\r\n" + body).split(delimiter)
    parts: list[tuple[str, bytes]] = []
    for piece in pieces[1:]:
        if piece.startswith(b"--"):
            return parts
        line_end = piece.find(b"\r\n")
        head_end = piece.find(b"\r\n\r\n", line_end)
        if line_end < 0 or head_end < 0:
            raise UnsupportedMediaType("a part of the multipart/related body has no header end")
        media = ""
        for line in piece[line_end + 2 : head_end].split(b"\r\n"):
            name, _, value = line.decode("latin-1").partition(":")
            if name.strip().lower() == "content-type":
                media = value.split(";")[0].strip().lower()
        parts.append((media, piece[head_end + 4 :]))
    raise UnsupportedMediaType("the multipart/related body has no closing delimiter")


def _failed(reason: int, parsed: ParsedInstance | None) -> dict[str, Any]:
    item: dict[str, Any] = {"00081197": {"vr": "US", "Value": [reason]}}
    if parsed is not None:
        item["00081150"] = {"vr": "UI", "Value": [parsed.sop_class_uid]}
        item["00081155"] = {"vr": "UI", "Value": [parsed.sop_uid]}
    return item


@router.post(
    "/studies",
    responses={
        200: {"content": {DICOM_JSON: {}}, "description": "every instance stored"},
        202: {"content": {DICOM_JSON: {}}, "description": "some instances stored"},
        409: {"content": {DICOM_JSON: {}}, "description": "no instance stored"},
    },
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"multipart/related": {"schema": {"type": "string", "format": "binary"}}},
        }
    },
)
async def store_studies(
    request: Request, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> JSONResponse:
    """STOW-RS: store the DICOM files of a ``multipart/related`` body, each under the
    patient its ``PatientID`` names (the caller's patients only); PS3.18 DICOM JSON."""
    parts = split_related(await radiology._body(request), request.headers.get("content-type", ""))
    ctx = _ctx(request)
    stored: list[dict[str, Any]] = []
    failed: list[dict[str, Any]] = []
    for media, data in parts:
        parsed: ParsedInstance | None = None
        try:
            if media not in ("", DICOM_MEDIA_TYPE):
                raise UnsupportedMediaType("a part is not application/dicom")
            parsed = await asyncio.to_thread(parse_instance, data)
            patient = await db.scalar(
                select(Patient).where(Patient.identifier == parsed.patient_id)
            )
            if patient is None:
                raise AccessDenied("no patient of yours has this MRN")
            grant = await check_patient(db, audit, principal, patient.id, AuditAction.create,
                                        radiology.ENTITY)  # fmt: skip
            view, _ = await radiology.store_instance(ctx, audit, principal, patient, grant,
                                                     parsed, data)  # fmt: skip
        except ConflictError:
            await db.rollback()
            failed.append(_failed(DUPLICATE_SOP, parsed))
            continue
        except (RecordError, AccessDenied):
            await db.rollback()
            failed.append(_failed(CANNOT_UNDERSTAND, parsed))
            continue
        stored.append({
            "00081150": {"vr": "UI", "Value": [view.sop_class_uid]},
            "00081155": {"vr": "UI", "Value": [view.sop_uid]},
            "00081190": {"vr": "UR", "Value": [view.url]},
        })  # fmt: skip
    answer: dict[str, Any] = {}
    if stored:
        answer["00081199"] = {"vr": "SQ", "Value": stored}
    if failed:
        answer["00081198"] = {"vr": "SQ", "Value": failed}
    status = 200 if stored and not failed else 202 if stored else 409
    return JSONResponse(answer, status_code=status, media_type=DICOM_JSON)
