"""Patients: records, care team assignment, visits, and emergency (break-glass) access."""

from __future__ import annotations

import math
import re
import uuid
from datetime import timedelta
from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import delete, func, or_, select
from sqlalchemy.exc import IntegrityError

from admin import unscheduled
from admin.api.deps import CtxDep
from admin.api.paging import PageDep, fetch_page
from admin.schemas import (
    BreakGlassPublic,
    BreakGlassRequest,
    CareTeamAssign,
    CareTeamPublic,
    Page,
    PatientCreate,
    PatientMerge,
    PatientMerged,
    PatientPublic,
    PatientUpdate,
    VisitPublic,
)
from admin.visits import visit_public
from shared.api.access import check_patient, patient_filter, sees_comments, visit_filter
from shared.api.deps import AdminDep, AuditDep, DbDep, PrincipalDep, StaffDep, require
from shared.api.problems import TooManyRequests, problem_responses
from shared.db import BreakGlassGrant, CareTeamMember, Encounter, Patient, Role, User, utcnow
from shared.db.audit import AuditAction, AuditOutcome
from shared.errors import ConflictError, NotFoundError, RuleViolation

#: Fields a PATCH may clear with null; null elsewhere means "no change".
NULLABLE = frozenset({"birth_date", "ward"})
#: A break-glass reason needs this many distinct words (of two letters or more) ...
REASON_MIN_WORDS = 3
#: ... and this many distinct letters: "aaaaaaaaaa" or "help help help" say nothing.
REASON_MIN_LETTERS = 5
_WORD = re.compile(r"[^\W\d_]{2,}")


def check_reason(reason: str) -> None:
    """Refuse a degenerate break-glass reason (one repeated letter or word, digits, dots).

    Raises
    ------
    RuleViolation
        Fewer than :data:`REASON_MIN_WORDS` distinct words or :data:`REASON_MIN_LETTERS`
        distinct letters.
    """
    words = {w.casefold() for w in _WORD.findall(reason)}
    letters = {c for w in words for c in w}
    if len(words) < REASON_MIN_WORDS or len(letters) < REASON_MIN_LETTERS:
        raise RuleViolation(
            f"the reason must say what happened, in at least {REASON_MIN_WORDS} different words",
            field="reason",
        )


router = APIRouter(
    prefix="/patients", tags=["patients"], responses=problem_responses(400, 401, 403, 422)
)


@router.post("", status_code=201, response_model=PatientPublic, responses=problem_responses(409))
async def create_patient(body: PatientCreate, db: DbDep, _: AdminDep, audit: AuditDep) -> Patient:
    patient = Patient(id=uuid.uuid4(), **body.model_dump())
    db.add(patient)
    try:
        await db.flush()
    except IntegrityError as exc:
        raise ConflictError("a patient with this identifier exists", field="identifier") from exc
    await audit.record(AuditAction.create, "Patient", patient.id, patient_id=patient.id)
    await audit.commit()
    return patient


@router.get("", response_model=Page[PatientPublic])
async def list_patients(
    db: DbDep,
    principal: StaffDep,
    audit: AuditDep,
    page: PageDep,
    identifier: Annotated[str | None, Query(max_length=64)] = None,
    q: Annotated[str | None, Query(max_length=100, description="name contains")] = None,
    active: bool | None = None,
) -> Page[PatientPublic]:
    """Patients the caller may see: all for admins, the care team's for physicians."""
    query = (
        select(Patient)
        .where(patient_filter(principal))
        .order_by(Patient.family_name, Patient.given_name, Patient.id)
    )
    if identifier is not None:
        query = query.where(Patient.identifier == identifier)
    if active is not None:
        query = query.where(Patient.active == active)
    if q:
        pattern = f"%{q}%"
        query = query.where(
            or_(Patient.family_name.ilike(pattern), Patient.given_name.ilike(pattern))
        )
    rows, total = await fetch_page(db, query, page)
    await audit.record(
        AuditAction.read,
        "Patient",
        None,
        detail={"count": len(rows), "patient_ids": [str(r.id) for r in rows]},
    )
    await audit.commit()
    return page.wrap([PatientPublic.model_validate(r) for r in rows], total)


async def _get(db: DbDep, patient_id: uuid.UUID) -> Patient:
    patient = await db.get(Patient, patient_id)
    if patient is None:
        raise NotFoundError("no such patient")
    return patient


@router.get("/{patient_id}", response_model=PatientPublic, responses=problem_responses(404))
async def read_patient(
    patient_id: uuid.UUID, db: DbDep, principal: PrincipalDep, audit: AuditDep
) -> Patient:
    grant = await check_patient(db, audit, principal, patient_id)
    patient = await _get(db, patient_id)
    await audit.record(
        AuditAction.read,
        "Patient",
        patient.id,
        patient_id=patient.id,
        break_glass=grant.break_glass,
        reason=grant.reason,
    )
    await audit.commit()
    return patient


@router.patch("/{patient_id}", response_model=PatientPublic, responses=problem_responses(404))
async def update_patient(
    patient_id: uuid.UUID, body: PatientUpdate, db: DbDep, _: AdminDep, audit: AuditDep
) -> Patient:
    """Change demographics; ``active: false`` deactivates the record (nothing is deleted).
    A merged record (a tombstone) is not changed: 409."""
    patient = await _get(db, patient_id)
    if patient.merged_into_id is not None:
        raise ConflictError(
            f"this record was merged into {patient.merged_into_id}: change that one"
        )
    changes = {
        k: v
        for k, v in body.model_dump(exclude_unset=True).items()
        if v is not None or k in NULLABLE
    }
    for key, value in changes.items():
        setattr(patient, key, value)
    await audit.record(
        AuditAction.update,
        "Patient",
        patient.id,
        patient_id=patient.id,
        detail={"fields": sorted(changes)},
    )
    await audit.commit()
    return patient


@router.post(
    "/{patient_id}/merge", response_model=PatientMerged, responses=problem_responses(404, 409)
)
async def merge_patient(
    patient_id: uuid.UUID, body: PatientMerge, db: DbDep, _: AdminDep, audit: AuditDep
) -> PatientMerged:
    """Merge a patient registered as unknown (at an unscheduled encounter) into the real
    record ``target_id``: bookings, visits (their measurements and media with them) and
    sensor readings move; the unknown record stays as an inactive tombstone naming the
    target (never deleted: the audit trail refers to it). Refused (422) into itself, from an
    identified patient, into an unknown, merged or inactive one; 409 once merged, or while
    one of its visits is in progress."""
    source, target, moved = await unscheduled.merge_unknown(db, patient_id, body.target_id)
    await audit.record(
        AuditAction.update,
        "Patient",
        source.id,
        patient_id=source.id,
        detail={"merged_into": str(target.id), "moved": moved},
    )
    await audit.record(
        AuditAction.update,
        "Patient",
        target.id,
        patient_id=target.id,
        detail={"merged_from": str(source.id), "moved": moved},
    )
    await audit.commit()
    return PatientMerged(
        patient=PatientPublic.model_validate(target), merged_from=source.id, moved=moved
    )


@router.get(
    "/{patient_id}/visits", response_model=Page[VisitPublic], responses=problem_responses(404)
)
async def patient_visits(
    patient_id: uuid.UUID,
    db: DbDep,
    principal: PrincipalDep,
    audit: AuditDep,
    page: PageDep,
) -> Page[VisitPublic]:
    """A patient's visits, newest first."""
    grant = await check_patient(db, audit, principal, patient_id, entity_type="Encounter")
    query = select(Encounter).where(Encounter.patient_id == patient_id)
    if not grant.break_glass:
        query = query.where(visit_filter(principal))
    query = query.order_by(Encounter.period_start.desc(), Encounter.id)
    rows, total = await fetch_page(db, query, page)
    if not rows:  # no visits yet, or no such patient?
        await _get(db, patient_id)
    await audit.record(
        AuditAction.read,
        "Encounter",
        None,
        patient_id=patient_id,
        break_glass=grant.break_glass,
        reason=grant.reason,
        detail={"count": len(rows)},
    )
    await audit.commit()
    show = sees_comments(principal)
    return page.wrap([visit_public(r, show) for r in rows], total)


@router.get(
    "/{patient_id}/care-team", response_model=list[CareTeamPublic], responses=problem_responses(404)
)
async def care_team(
    patient_id: uuid.UUID, db: DbDep, _: AdminDep, audit: AuditDep
) -> list[CareTeamMember]:
    """The physicians assigned to the patient."""
    await _get(db, patient_id)
    rows = await db.execute(
        select(CareTeamMember)
        .where(CareTeamMember.patient_id == patient_id)
        .order_by(CareTeamMember.assigned_at)
    )
    members = list(rows.scalars().all())
    await audit.record(AuditAction.read, "CareTeam", None, patient_id=patient_id)
    await audit.commit()
    return members


@router.post(
    "/{patient_id}/care-team",
    status_code=201,
    response_model=CareTeamPublic,
    responses=problem_responses(404, 409),
)
async def assign_physician(
    patient_id: uuid.UUID, body: CareTeamAssign, db: DbDep, _: AdminDep, audit: AuditDep
) -> CareTeamMember:
    """Assign a physician to treat the patient."""
    await _get(db, patient_id)
    physician = await db.get(User, body.practitioner_id)
    if physician is None or physician.role != Role.physician or not physician.active:
        raise RuleViolation(
            "practitioner_id does not name an active physician", field="practitioner_id"
        )
    member = CareTeamMember(
        patient_id=patient_id, practitioner_id=physician.id, assigned_at=utcnow()
    )
    db.add(member)
    try:
        await db.flush()
    except IntegrityError as exc:
        raise ConflictError("the physician is on this care team already") from exc
    await audit.record(AuditAction.create, "CareTeam", physician.id, patient_id=patient_id)
    await audit.commit()
    return member


@router.delete(
    "/{patient_id}/care-team/{practitioner_id}", status_code=204, responses=problem_responses(404)
)
async def unassign_physician(
    patient_id: uuid.UUID, practitioner_id: uuid.UUID, db: DbDep, _: AdminDep, audit: AuditDep
) -> None:
    result = await db.execute(
        delete(CareTeamMember).where(
            CareTeamMember.patient_id == patient_id,
            CareTeamMember.practitioner_id == practitioner_id,
        )
    )
    if not getattr(result, "rowcount", 0):
        raise NotFoundError("the physician is not on this care team")
    await audit.record(AuditAction.delete, "CareTeam", practitioner_id, patient_id=patient_id)
    await audit.commit()


@router.post(
    "/{patient_id}/break-glass",
    status_code=201,
    response_model=BreakGlassPublic,
    responses=problem_responses(404, 429),
)
async def break_glass(
    patient_id: uuid.UUID,
    body: BreakGlassRequest,
    db: DbDep,
    ctx: CtxDep,
    audit: AuditDep,
    principal: Annotated[object, require(Role.physician)],
) -> BreakGlassGrant:
    """Emergency access to a patient outside the caller's care team.

    Needs a reason (10+ characters, a few distinct words); lasts ``break_glass_ttl_s``; at
    most ``break_glass_max_grants`` per physician in ``break_glass_window_s`` (then 429,
    audited as denied). The grant and every access under it are flagged ``break_glass`` in
    the audit trail for review; the grant's entry counts the physician's grants in the
    window (``grants_in_window``, ``repeated``).
    """
    check_reason(body.reason)
    await _get(db, patient_id)
    assert audit.principal is not None
    user_id = audit.principal.id
    settings = ctx.settings
    now = utcnow()
    # One physician's grants are counted one at a time (PostgreSQL: a row lock on the
    # account; SQLite serialises writers anyway).
    await db.execute(select(User.id).where(User.id == user_id).with_for_update())
    window_start = now - timedelta(seconds=settings.break_glass_window_s)
    recent = (
        await db.execute(
            select(func.count(), func.min(BreakGlassGrant.granted_at)).where(
                BreakGlassGrant.user_id == user_id, BreakGlassGrant.granted_at > window_start
            )
        )
    ).one()
    count, oldest = int(recent[0]), recent[1]
    if count >= settings.break_glass_max_grants:
        await db.rollback()
        await audit.record(
            AuditAction.execute,
            "BreakGlass",
            None,
            patient_id=patient_id,
            outcome=AuditOutcome.denied,
            break_glass=True,
            reason=body.reason,
            detail={"rate_limited": True, "grants_in_window": count},
        )
        await audit.commit()
        free_at = (oldest or now) + timedelta(seconds=settings.break_glass_window_s)
        raise TooManyRequests(
            f"at most {settings.break_glass_max_grants} emergency grants in "
            f"{settings.break_glass_window_s} s; ask the patient's care team",
            retry_after_s=math.ceil((free_at - now).total_seconds()),
        )
    grant = BreakGlassGrant(
        id=uuid.uuid4(),
        user_id=user_id,
        patient_id=patient_id,
        reason=body.reason,
        granted_at=now,
        expires_at=now + timedelta(seconds=settings.break_glass_ttl_s),
    )
    db.add(grant)
    await audit.record(
        AuditAction.execute,
        "BreakGlass",
        grant.id,
        patient_id=patient_id,
        break_glass=True,
        reason=body.reason,
        detail={"grants_in_window": count + 1, "repeated": count > 0},
    )
    await audit.commit()
    return grant
