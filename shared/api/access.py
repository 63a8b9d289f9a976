"""Who may see which patient data: the role rules, as queries.

============  ==========================================================================
role          may read
============  ==========================================================================
admin         every record (manages them); visit comments are not shown
physician     patients in their care team, or under a live break-glass grant (flagged);
              those patients' visits and appointments, and their own bookings
nurse         the appointments and visits she escorts, and those patients
robot         its own agenda only
============  ==========================================================================

A denied access to patient data is itself audited (outcome ``denied``); whatever the
request had staged is rolled back first.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from typing import Any

from sqlalchemy import ColumnElement, exists, or_, select, true
from sqlalchemy.ext.asyncio import AsyncSession
from sqlalchemy.orm import InstrumentedAttribute

from shared.api.deps import ROBOT_ROLE, AuditRecorder, Principal
from shared.db import Appointment, BreakGlassGrant, CareTeamMember, Encounter, Patient, Role, utcnow
from shared.db.audit import AuditAction
from shared.errors import AccessDenied

#: A patient id column (in a correlated query) or one patient's id.
PatientRef = ColumnElement[uuid.UUID] | InstrumentedAttribute[uuid.UUID] | uuid.UUID


@dataclass(frozen=True)
class PatientGrant:
    """Why access to one patient is allowed.

    Attributes
    ----------
    patient_id : uuid.UUID
        The patient.
    break_glass : bool
        Allowed only by a live emergency grant (the access is flagged in the audit trail).
    reason : str or None
        The grant's stated reason.
    """

    patient_id: uuid.UUID
    break_glass: bool = False
    reason: str | None = None


def in_care_team(user_id: uuid.UUID, patient: PatientRef) -> ColumnElement[bool]:
    """Whether physician ``user_id`` is on the care team of ``patient`` (an SQL condition)."""
    return exists().where(
        CareTeamMember.patient_id == patient, CareTeamMember.practitioner_id == user_id
    )


def escorted_by(nurse_id: uuid.UUID, patient: PatientRef) -> ColumnElement[bool]:
    """Whether nurse ``nurse_id`` escorts an appointment or a visit of ``patient`` (SQL)."""
    return or_(
        exists().where(Appointment.patient_id == patient, Appointment.nurse_id == nurse_id),
        exists().where(Encounter.patient_id == patient, Encounter.nurse_id == nurse_id),
    )


def patient_filter(p: Principal) -> ColumnElement[bool]:
    """Rows of :class:`Patient` the principal may list (break-glass never lists)."""
    if p.role == Role.admin:
        return true()
    if p.role == Role.physician:
        return in_care_team(p.id, Patient.id)
    if p.role == Role.nurse:
        return escorted_by(p.id, Patient.id)
    return Patient.id.is_(None)


def appointment_filter(p: Principal) -> ColumnElement[bool]:
    """Rows of :class:`Appointment` the principal may list (a robot: its own agenda)."""
    if p.role == Role.admin:
        return true()
    if p.role == Role.physician:
        return or_(
            Appointment.practitioner_id == p.id,
            in_care_team(p.id, Appointment.patient_id),
        )
    if p.role == Role.nurse:
        return Appointment.nurse_id == p.id
    if p.role == ROBOT_ROLE:
        return Appointment.robot_id == p.id
    return Appointment.id.is_(None)


def visit_filter(p: Principal) -> ColumnElement[bool]:
    """Rows of :class:`Encounter` (visits) the principal may list."""
    if p.role == Role.admin:
        return true()
    if p.role == Role.physician:
        return or_(
            Encounter.practitioner_id == p.id,
            in_care_team(p.id, Encounter.patient_id),
        )
    if p.role == Role.nurse:
        return Encounter.nurse_id == p.id
    return Encounter.id.is_(None)


def sees_comments(p: Principal) -> bool:
    """Only physicians read the clinical notes of the visits they may see."""
    return p.role == Role.physician


async def live_break_glass(
    db: AsyncSession, user_id: uuid.UUID, patient_id: uuid.UUID
) -> BreakGlassGrant | None:
    """The unexpired emergency grant of ``user_id`` on ``patient_id`` lasting longest, if any."""
    row = await db.execute(
        select(BreakGlassGrant)
        .where(
            BreakGlassGrant.user_id == user_id,
            BreakGlassGrant.patient_id == patient_id,
            BreakGlassGrant.expires_at > utcnow(),
        )
        .order_by(BreakGlassGrant.expires_at.desc())
        .limit(1)
    )
    return row.scalar_one_or_none()


async def audit_denial(
    db: AsyncSession,
    audit: AuditRecorder,
    action: AuditAction,
    entity_type: str,
    entity_id: object,
    patient_id: uuid.UUID | None,
    *,
    detail: dict[str, Any] | None = None,
) -> None:
    """Record a refused access: the request's staged work is dropped, the denial committed.

    (One transaction, not a side one: on SQLite a second writer would wait for this one.)
    The request's refusal is then recorded: a router's :func:`~shared.api.deps.audit_refusals`
    does not record it again.

    Parameters
    ----------
    db : AsyncSession
        The request's session; rolled back, then the denial committed on it.
    audit : AuditRecorder
        The request's recorder.
    action : AuditAction
        What was attempted.
    entity_type : str
        The kind of record.
    entity_id : object
        The record's id.
    patient_id : uuid.UUID or None
        The patient whose data it is.
    detail : dict, optional
        Further facts (never patient data).
    """
    if db is not audit.db:
        await db.rollback()
    await audit.deny(action, entity_type, entity_id, patient_id=patient_id, detail=detail)


async def check_patient(
    db: AsyncSession,
    audit: AuditRecorder,
    p: Principal,
    patient_id: uuid.UUID,
    action: AuditAction = AuditAction.read,
    entity_type: str = "Patient",
) -> PatientGrant:
    """Allow ``p`` to reach ``patient_id``'s data or raise :class:`AccessDenied` (audited).

    Parameters
    ----------
    db : AsyncSession
        The request's session.
    audit : AuditRecorder
        The request's recorder (a denial is recorded and committed).
    p : Principal
        The caller.
    patient_id : uuid.UUID
        The patient.
    action : AuditAction, optional
        What is attempted (recorded on denial).
    entity_type : str, optional
        The kind of record reached (recorded on denial).

    Returns
    -------
    PatientGrant
        Why it is allowed (care team, escort, admin, or a break-glass grant).

    Raises
    ------
    AccessDenied
        Neither the role, the care team, an escort, nor a live grant allows it.
    """
    if p.role == Role.admin:
        return PatientGrant(patient_id)
    allowed = False
    if p.role == Role.physician:
        allowed = bool(await db.scalar(select(in_care_team(p.id, patient_id))))
        if not allowed:
            grant = await live_break_glass(db, p.id, patient_id)
            if grant is not None:
                return PatientGrant(patient_id, break_glass=True, reason=grant.reason)
    elif p.role == Role.nurse:
        allowed = bool(await db.scalar(select(escorted_by(p.id, patient_id))))
    if not allowed:
        await audit_denial(db, audit, action, entity_type, patient_id, patient_id)
        raise AccessDenied("you are not on this patient's care team")
    return PatientGrant(patient_id)
