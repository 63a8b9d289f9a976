"""Unscheduled encounters of mobile units, and the merge of an unknown patient.

An ambulance's robot picks up a patient with no booking: :func:`open_encounter` books the
robot now, for the physician on call (:mod:`shared.db.oncall`) escorted by the nurse on call,
for the patient named by an MRN or, unidentified, for a new record flagged ``unknown``
(identifier ``unknown-<hex>``, no name or birth date invented). The physician joins the
patient's care team. The robot then runs the booking as any other: the file server opens the
encounter from it when the robot connects.

Once the patient is identified, :func:`merge_unknown` moves the unknown record's bookings,
visits (with their measurements and media, which hang off the visit) and sensor readings to
the real record, and retires the unknown one as an inactive tombstone pointing to it. It is
kept, never deleted: the audit trail, append-only, goes on naming it. Its break-glass grants
and care-team rows stay with the tombstone: a grant or an assignment for an unidentified
patient does not open the real patient's whole record.
"""

from __future__ import annotations

import secrets
import uuid
from datetime import datetime, timedelta

from sqlalchemy import exists, func, select, update
from sqlalchemy.ext.asyncio import AsyncSession

from admin import bookings
from admin.schemas import AppointmentCreate, UnscheduledCreate
from shared.db import (
    Appointment,
    CareTeamMember,
    Encounter,
    EncounterStatus,
    OnCallShift,
    Patient,
    RadiologyInstance,
    Role,
    SensorReading,
    User,
    utcnow,
)
from shared.errors import ConflictError, NotFoundError, RuleViolation

#: The family name of an unknown patient's record (no name is invented: this says "absent").
UNKNOWN_NAME = "Unknown"
#: What an unscheduled booking says it is.
DESCRIPTION = "unscheduled encounter"


async def on_call(db: AsyncSession, role: Role, at: datetime) -> User | None:
    """The active ``role`` (physician or nurse) on call at ``at``: the shift that began
    first, then the lowest shift id."""
    return await db.scalar(
        select(User)
        .join(OnCallShift, OnCallShift.user_id == User.id)
        .where(
            User.role == role,
            User.active.is_(True),
            OnCallShift.starts_at <= at,
            OnCallShift.ends_at > at,
        )
        .order_by(OnCallShift.starts_at, OnCallShift.id)
        .limit(1)
    )


def unknown_identifier() -> str:
    """A fresh identifier for an unidentified patient: ``unknown-`` and 10 hex digits."""
    return f"unknown-{secrets.token_hex(5)}"


async def open_encounter(
    db: AsyncSession, robot_id: uuid.UUID, body: UnscheduledCreate
) -> tuple[Appointment, Patient, bool]:
    """Stage the unscheduled booking of ``robot_id`` from now (not committed).

    Returns
    -------
    (Appointment, Patient, bool)
        The booking, its patient, and whether the physician was added to the patient's care
        team by it.

    Raises
    ------
    ConflictError
        Nobody (no physician, or no nurse) is on call now; the robot is booked now.
    RuleViolation
        The MRN names no active patient, or a merged one.
    """
    now = utcnow()
    physician = await on_call(db, Role.physician, now)
    if physician is None:
        raise ConflictError("no physician is on call now", code="nobody-on-call")
    nurse = await on_call(db, Role.nurse, now)
    if nurse is None:
        raise ConflictError("no nurse is on call now to escort the visit", code="nobody-on-call")
    if body.patient_identifier is not None:
        patient = await db.scalar(
            select(Patient).where(Patient.identifier == body.patient_identifier)
        )
        if patient is None or not patient.active:
            raise RuleViolation(
                "patient_identifier does not name an active patient", field="patient_identifier"
            )
    else:
        patient = Patient(
            id=uuid.uuid4(),
            identifier=unknown_identifier(),
            family_name=UNKNOWN_NAME,
            given_name=UNKNOWN_NAME,
            unknown=True,
        )
        db.add(patient)
        await db.flush()
    appt, _ = await bookings.book(
        db,
        AppointmentCreate(
            robot_id=robot_id,
            patient_id=patient.id,
            practitioner_id=physician.id,
            nurse_id=nurse.id,
            starts_at=now,
            ends_at=now + timedelta(minutes=body.minutes),
            description=DESCRIPTION,
        ),
    )
    joined = not await db.scalar(
        select(
            exists().where(
                CareTeamMember.patient_id == patient.id,
                CareTeamMember.practitioner_id == physician.id,
            )
        )
    )
    if joined:
        db.add(CareTeamMember(patient_id=patient.id, practitioner_id=physician.id, assigned_at=now))
        await db.flush()
    return appt, patient, joined


async def merge_unknown(
    db: AsyncSession, unknown_id: uuid.UUID, target_id: uuid.UUID
) -> tuple[Patient, Patient, dict[str, int]]:
    """Move everything of the unknown patient ``unknown_id`` to ``target_id`` and retire the
    unknown record as a tombstone (staged, not committed).

    Returns
    -------
    (Patient, Patient, dict)
        The tombstone, the target, and the rows moved by table.

    Raises
    ------
    NotFoundError
        No such patient (either).
    RuleViolation
        The same patient; the source is not an unknown patient; the target is unknown
        itself, merged or inactive.
    ConflictError
        The source was merged already, or one of its visits is in progress (its live
        readings would still arrive under the unknown record).
    """
    if unknown_id == target_id:
        raise RuleViolation("a patient is not merged into itself", field="target_id")
    source = await db.get(Patient, unknown_id, with_for_update=True)
    if source is None:
        raise NotFoundError("no such patient")
    target = await db.get(Patient, target_id, with_for_update=True)
    if target is None:
        raise RuleViolation("target_id does not name a patient", field="target_id")
    if source.merged_into_id is not None:
        raise ConflictError(f"this patient was merged into {source.merged_into_id} already")
    if not source.unknown:
        raise RuleViolation("only a patient registered as unknown is merged into another")
    if target.unknown or target.merged_into_id is not None or not target.active:
        raise RuleViolation(
            "the target must be an active, identified patient (not unknown, not merged)",
            field="target_id",
        )
    live = await db.scalar(
        select(func.count())
        .select_from(Encounter)
        .where(Encounter.patient_id == source.id, Encounter.status == EncounterStatus.in_progress)
    )
    if live:
        raise ConflictError("a visit of this patient is in progress: merge once it has ended")
    moved: dict[str, int] = {}
    for name, model in (
        ("appointment", Appointment),
        ("encounter", Encounter),
        ("sensor_reading", SensorReading),
        ("radiology_instance", RadiologyInstance),
    ):
        result = await db.execute(
            update(model)
            .where(model.patient_id == source.id)
            .values(patient_id=target.id)
            .execution_options(synchronize_session=False)
        )
        moved[name] = int(getattr(result, "rowcount", 0) or 0)
    now = utcnow()
    source.active = False
    source.merged_into_id = target.id
    source.merged_at = now
    await db.flush()
    return source, target, moved
