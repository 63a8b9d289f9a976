"""A patient's radiology studies: DICOM files imported, listed and retrieved per patient.

==================================================  ==========================================
route                                               answer
==================================================  ==========================================
``POST /patients/{id}/radiology``                   store one DICOM Part-10 file (the body,
                                                    ``application/dicom``): 201 and its index
                                                    entry; 200 for the same file again
``GET /patients/{id}/radiology[?study=&series=]``   the patient's instances (QIDO-RS-like:
                                                    by study and series UID), study order
``GET /patients/{id}/radiology/{sop_uid}``          the file, byte for byte as imported
                                                    (WADO-RS-like, ``application/dicom``)
==================================================  ==========================================

STOW-RS (``POST /studies``, :mod:`file_server.api.dicomweb`) stores through
:func:`store_instance` as well.

A file is taken only if :func:`file_server.dicom.parse_instance` finds it whole and readable
and its ``PatientID`` equals the patient's MRN; every refusal is an RFC 9457 problem
(``not-dicom`` 415, ``dicom-invalid`` 422, ``wrong-patient`` 422, ``too-large`` 413,
``conflict`` 409 for a SOP instance stored already with other bytes) and nothing is stored.
The file is kept sealed in the blob store as the visits' segments are
(:func:`~file_server.storage.sealing.seal_object` with ``object_id`` the row's id and the
patient's id in the visit's place), under ``radiology/<patient>/<row id>.dcm.tso``; its
plaintext SHA-256 is checked on every read.

Access is the patient's care team, as ``GET /patients/{id}/wound-progress``
(:func:`shared.api.access.check_patient`): the patient's physicians (or another under a
live break-glass grant, flagged), the nurses who escort the patient; other physicians and
nurses 403, audited as denied under the patient; admins and robots 403 by role; an unknown
patient 404. Every import and read is audited (entity ``RadiologyInstance``) with the
patient's id.
"""

from __future__ import annotations

import asyncio
import hashlib
import uuid
from typing import Annotated

from fastapi import APIRouter, Path, Query, Request, Response
from pydantic import BaseModel, Field
from sqlalchemy import select

from file_server.api.records import MediaIntegrityError, _ctx
from file_server.api.uploads import read_body
from file_server.context import ServerContext
from file_server.dicom import DICOM_MEDIA_TYPE, ParsedInstance, WrongPatient, parse_instance
from file_server.storage.base import BlobMissing, IntegrityError
from file_server.storage.sealing import open_object, seal_object
from shared.api.access import PatientGrant, check_patient
from shared.api.deps import AuditDep, AuditRecorder, ClinicianDep, DbDep, Principal
from shared.api.problems import problem_responses
from shared.db import Patient, RadiologyInstance
from shared.db.audit import AuditAction, AuditOutcome
from shared.errors import ConflictError, NotFoundError

router = APIRouter(tags=["radiology"], responses=problem_responses(401, 403, 404, 422))

#: The audit trail's entity type of every access here.
ENTITY = "RadiologyInstance"
#: Largest file imported, bytes (a CT series is many files; one file is rarely above this).
MAX_IMPORT = 256 << 20

PatientId = Annotated[uuid.UUID, Path(description="the patient id")]
Uid = Annotated[str, Path(pattern=r"^[0-9.]{1,64}$", description="the SOP Instance UID")]
UidQuery = Annotated[str | None, Query(pattern=r"^[0-9.]{1,64}$")]


class InstanceView(BaseModel):
    """One stored DICOM instance (its identifiers; no PHI beyond the patient's id)."""

    id: uuid.UUID
    patient_id: uuid.UUID
    study_uid: str = Field(description="StudyInstanceUID (0020,000D)")
    series_uid: str = Field(description="SeriesInstanceUID (0020,000E)")
    sop_uid: str = Field(description="SOPInstanceUID (0008,0018)")
    sop_class_uid: str
    transfer_syntax_uid: str
    modality: str | None
    study_date: str | None = Field(description="YYYYMMDD")
    study_description: str | None
    series_number: int | None
    instance_number: int | None
    size_bytes: int
    sha256: str = Field(description="of the file as imported")
    created_at: str
    url: str = Field(description="where the file is retrieved")


class InstanceList(BaseModel):
    """``GET /patients/{id}/radiology``: the patient's instances."""

    patient_id: uuid.UUID
    instances: list[InstanceView]


def _view(row: RadiologyInstance) -> InstanceView:
    return InstanceView(
        id=row.id,
        patient_id=row.patient_id,
        study_uid=row.study_uid,
        series_uid=row.series_uid,
        sop_uid=row.sop_uid,
        sop_class_uid=row.sop_class_uid,
        transfer_syntax_uid=row.transfer_syntax_uid,
        modality=row.modality,
        study_date=row.study_date,
        study_description=row.study_description,
        series_number=row.series_number,
        instance_number=row.instance_number,
        size_bytes=row.size_bytes,
        sha256=row.sha256,
        created_at=row.created_at.isoformat().replace("+00:00", "Z"),
        url=f"/patients/{row.patient_id}/radiology/{row.sop_uid}",
    )


async def _patient(
    db: DbDep, audit: AuditRecorder, principal: Principal, patient_id: uuid.UUID,
    action: AuditAction,
) -> tuple[Patient, PatientGrant]:  # fmt: skip
    grant = await check_patient(db, audit, principal, patient_id, action, ENTITY)
    patient = await db.get(Patient, patient_id)
    if patient is None:
        raise NotFoundError("no such patient")
    return patient, grant


async def _body(request: Request) -> bytes:
    return await read_body(request, MAX_IMPORT, "a DICOM file imported")


@router.post(
    "/patients/{patient_id}/radiology",
    status_code=201,
    response_model=InstanceView,
    responses=problem_responses(409, 413, 415),
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {DICOM_MEDIA_TYPE: {"schema": {"type": "string", "format": "binary"}}},
        }
    },
)
async def import_instance(
    request: Request,
    response: Response,
    patient_id: PatientId,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
) -> InstanceView:
    """Store one DICOM Part-10 file (the request body) of this patient: its ``PatientID``
    must be the patient's MRN. 201 with its index entry; the same file again is 200."""
    patient, grant = await _patient(db, audit, principal, patient_id, AuditAction.create)
    data = await _body(request)
    parsed = await asyncio.to_thread(parse_instance, data)
    view, created = await store_instance(_ctx(request), audit, principal, patient, grant,
                                         parsed, data)  # fmt: skip
    if not created:
        response.status_code = 200
    return view


async def store_instance(
    ctx: ServerContext,
    audit: AuditRecorder,
    principal: Principal,
    patient: Patient,
    grant: PatientGrant,
    parsed: ParsedInstance,
    data: bytes,
) -> tuple[InstanceView, bool]:
    """Seal and index one checked file of ``patient`` (the caller's access established);
    audited and committed.

    Parameters
    ----------
    ctx : ServerContext
        The blob store and the KEK.
    audit : AuditRecorder
        The request's recorder (its session is the request's).
    principal : Principal
        Who imports it.
    patient : Patient
        The patient it is filed under.
    grant : PatientGrant
        Why the caller may (break-glass is flagged in the audit entry).
    parsed : ParsedInstance
        What :func:`~file_server.dicom.parse_instance` read from ``data``.
    data : bytes
        The file.

    Returns
    -------
    tuple of (InstanceView, bool)
        The index entry, and whether it is new (False: the same file was stored already).

    Raises
    ------
    WrongPatient
        The file's ``PatientID`` is not the patient's MRN.
    ConflictError
        The SOP instance is stored already with other content.
    """
    db = audit.db
    if parsed.patient_id != patient.identifier:
        raise WrongPatient("the file's PatientID is not this patient's MRN: refused, not stored")
    digest = hashlib.sha256(data).hexdigest()
    held = await db.scalar(
        select(RadiologyInstance).where(RadiologyInstance.sop_uid == parsed.sop_uid)
    )
    if held is not None:
        if held.patient_id != patient.id or held.sha256 != digest:
            raise ConflictError("this SOP instance is stored already with other content")
        view = _view(held)
        await audit.record(AuditAction.read, ENTITY, held.id, patient_id=patient.id,
                           break_glass=grant.break_glass, reason=grant.reason,
                           detail={"view": "radiology-import", "duplicate": True})  # fmt: skip
        await audit.commit()
        return view, False
    row_id = uuid.uuid4()
    key = f"radiology/{patient.id}/{row_id.hex}.dcm.tso"
    sealed = await asyncio.to_thread(seal_object, ctx.keys.kek, str(row_id), str(patient.id), data)
    await ctx.store.put(key, sealed)
    row = RadiologyInstance(
        id=row_id,
        patient_id=patient.id,
        study_uid=parsed.study_uid,
        series_uid=parsed.series_uid,
        sop_uid=parsed.sop_uid,
        sop_class_uid=parsed.sop_class_uid,
        transfer_syntax_uid=parsed.transfer_syntax_uid,
        modality=parsed.modality,
        study_date=parsed.study_date,
        study_description=parsed.study_description,
        series_number=parsed.series_number,
        instance_number=parsed.instance_number,
        storage_key=key,
        size_bytes=len(data),
        sha256=digest,
        uploaded_by_id=principal.id,
    )
    try:
        db.add(row)
        await db.flush()
        view = _view(row)
        await audit.record(AuditAction.create, ENTITY, row_id, patient_id=patient.id,
                           break_glass=grant.break_glass, reason=grant.reason,
                           detail={"view": "radiology-import", "study": parsed.study_uid,
                                   "sop": parsed.sop_uid, "bytes": len(data)})  # fmt: skip
        await audit.commit()
    except BaseException:
        await ctx.store.delete(key)
        raise
    return view, True


@router.get("/patients/{patient_id}/radiology", response_model=InstanceList)
async def list_instances(
    patient_id: PatientId,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
    study: UidQuery = None,
    series: UidQuery = None,
) -> InstanceList:
    """The patient's stored instances, by study date, study, series and instance number;
    ``study`` and ``series`` (UIDs) narrow the search."""
    patient, grant = await _patient(db, audit, principal, patient_id, AuditAction.read)
    query = select(RadiologyInstance).where(RadiologyInstance.patient_id == patient.id)
    if study is not None:
        query = query.where(RadiologyInstance.study_uid == study)
    if series is not None:
        query = query.where(RadiologyInstance.series_uid == series)
    rows = (
        await db.scalars(
            query.order_by(
                RadiologyInstance.study_date,
                RadiologyInstance.study_uid,
                RadiologyInstance.series_number,
                RadiologyInstance.series_uid,
                RadiologyInstance.instance_number,
                RadiologyInstance.sop_uid,
            )
        )
    ).all()
    views = [_view(r) for r in rows]
    await audit.record(AuditAction.read, ENTITY, None, patient_id=patient.id,
                       break_glass=grant.break_glass, reason=grant.reason,
                       detail={"view": "radiology-list", "study": study, "series": series,
                               "instances": len(views)})  # fmt: skip
    await audit.commit()
    return InstanceList(patient_id=patient.id, instances=views)


@router.get(
    "/patients/{patient_id}/radiology/{sop_uid}",
    response_class=Response,
    responses={
        200: {"content": {DICOM_MEDIA_TYPE: {}}, "description": "the DICOM file"},
        **problem_responses(500),
    },
)
async def retrieve_instance(
    request: Request,
    patient_id: PatientId,
    sop_uid: Uid,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
) -> Response:
    """The stored file, byte for byte as imported (``application/dicom``)."""
    patient, grant = await _patient(db, audit, principal, patient_id, AuditAction.read)
    row = await db.scalar(
        select(RadiologyInstance).where(
            RadiologyInstance.patient_id == patient.id, RadiologyInstance.sop_uid == sop_uid
        )
    )
    if row is None:
        raise NotFoundError("the patient has no stored instance with this SOP Instance UID")
    ctx = _ctx(request)
    row_id, key, size, digest = row.id, row.storage_key, row.size_bytes, row.sha256
    try:
        try:
            sealed = await ctx.store.get(key)
        except BlobMissing as exc:
            raise IntegrityError("the instance's object is missing from storage") from exc
        data = await asyncio.to_thread(open_object, ctx.keys.kek, str(row_id), str(patient.id),
                                       sealed)  # fmt: skip
        if len(data) != size or hashlib.sha256(data).hexdigest() != digest:
            raise IntegrityError("the instance does not match its recorded size and SHA-256")
    except IntegrityError as exc:
        failure = {"view": "radiology-retrieve", "integrity": str(exc)[:200]}
        await audit.record(AuditAction.read, ENTITY, row_id, patient_id=patient_id,
                           outcome=AuditOutcome.failure, detail=failure)  # fmt: skip
        await audit.commit()
        raise MediaIntegrityError(
            f"stored media failed its integrity check and was not served: {exc}"
        ) from exc
    await audit.record(AuditAction.read, ENTITY, row_id, patient_id=patient.id,
                       break_glass=grant.break_glass, reason=grant.reason,
                       detail={"view": "radiology-retrieve", "sop": sop_uid})  # fmt: skip
    await audit.commit()
    return Response(
        data,
        media_type=DICOM_MEDIA_TYPE,
        headers={
            "Content-Disposition": f'attachment; filename="{sop_uid}.dcm"',
            "Cache-Control": "no-store",
            "X-Sha256": digest,
        },
    )
