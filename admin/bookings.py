"""Booking robots without double booking (the rule in :mod:`shared.db.scheduling`).

The overlap check runs inside the request's transaction: on SQLite that transaction is
``BEGIN IMMEDIATE``, so concurrent bookings are serialised and the check is exact; on
PostgreSQL concurrent checks can all pass, and the exclusion constraint then refuses all but
one insert (SQLSTATE 23P01). Either way the loser gets :class:`ConflictError` naming the
booking it collides with. A physician or nurse booked twice is only a warning.
"""

from __future__ import annotations

import uuid
from datetime import datetime
from typing import Any

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.ext.asyncio import AsyncSession
from sqlalchemy.orm import InstrumentedAttribute

from admin.schemas import AppointmentCreate, AppointmentUpdate, BookingWarning
from shared.db import RELEASED_STATUSES, Appointment, Patient, Robot, Role, User
from shared.errors import ConflictError, NotFoundError, RuleViolation


async def find_overlap(
    db: AsyncSession,
    column: InstrumentedAttribute[uuid.UUID],
    value: uuid.UUID,
    starts_at: datetime,
    ends_at: datetime,
    exclude_id: uuid.UUID | None = None,
) -> Appointment | None:
    """The earliest live booking with ``column == value`` overlapping ``[starts_at, ends_at)``."""
    query = (
        select(Appointment)
        .where(
            column == value,
            Appointment.status.not_in(RELEASED_STATUSES),
            Appointment.starts_at < ends_at,
            Appointment.ends_at > starts_at,
        )
        .order_by(Appointment.starts_at)
        .limit(1)
    )
    if exclude_id is not None:
        query = query.where(Appointment.id != exclude_id)
    return (await db.execute(query)).scalar_one_or_none()


def _robot_conflict(other: Appointment) -> ConflictError:
    return ConflictError(
        f"the robot is already booked from {other.starts_at.isoformat()} to "
        f"{other.ends_at.isoformat()} (appointment {other.id})",
        conflicting_appointment_id=other.id,
    )


async def _check_people(
    db: AsyncSession, robot_id: uuid.UUID, practitioner_id: uuid.UUID, nurse_id: uuid.UUID
) -> None:
    robot = await db.get(Robot, robot_id)
    if robot is None or not robot.active:
        raise RuleViolation("robot_id does not name an active robot", field="robot_id")
    for field, user_id, role in (
        ("practitioner_id", practitioner_id, Role.physician),
        ("nurse_id", nurse_id, Role.nurse),
    ):
        user = await db.get(User, user_id)
        if user is None or not user.active or user.role != role:
            raise RuleViolation(f"{field} does not name an active {role.value}", field=field)


async def _warnings(db: AsyncSession, appt: Appointment) -> list[BookingWarning]:
    warnings = []
    for code, column, value, who in (
        ("physician_double_booked", Appointment.practitioner_id, appt.practitioner_id, "physician"),
        ("nurse_double_booked", Appointment.nurse_id, appt.nurse_id, "nurse"),
    ):
        other = await find_overlap(db, column, value, appt.starts_at, appt.ends_at, appt.id)
        if other is not None:
            warnings.append(
                BookingWarning(
                    code=code,
                    message=f"the {who} is already booked then (appointment {other.id})",
                    conflicting_appointment_id=other.id,
                )
            )
    return warnings


async def _flush_or_conflict(db: AsyncSession, appt: Appointment) -> None:
    """Flush; if the database's own rule refuses the row, answer with the booking it hit."""
    robot_id, starts_at, ends_at, own_id = appt.robot_id, appt.starts_at, appt.ends_at, appt.id
    try:
        await db.flush()
    except IntegrityError as exc:
        await db.rollback()
        other = await find_overlap(db, Appointment.robot_id, robot_id, starts_at, ends_at, own_id)
        error = (
            _robot_conflict(other)
            if other is not None
            else ConflictError("the booking conflicts with another record")
        )
        await db.rollback()
        raise error from exc


async def book(
    db: AsyncSession, data: AppointmentCreate
) -> tuple[Appointment, list[BookingWarning]]:
    """Stage a new booking in ``db`` (not committed) and return it with its warnings."""
    patient = await db.get(Patient, data.patient_id)
    if patient is None or not patient.active:
        raise RuleViolation("patient_id does not name an active patient", field="patient_id")
    await _check_people(db, data.robot_id, data.practitioner_id, data.nurse_id)
    other = await find_overlap(
        db, Appointment.robot_id, data.robot_id, data.starts_at, data.ends_at
    )
    if other is not None:
        raise _robot_conflict(other)
    appt = Appointment(id=uuid.uuid4(), **data.model_dump())
    db.add(appt)
    await _flush_or_conflict(db, appt)
    return appt, await _warnings(db, appt)


async def reschedule(
    db: AsyncSession, appointment_id: uuid.UUID, data: AppointmentUpdate
) -> tuple[Appointment, list[BookingWarning]]:
    """Apply an update (times, people, status) under the same rules as :func:`book`."""
    appt = await db.get(Appointment, appointment_id)
    if appt is None:
        raise NotFoundError("no such appointment")
    changes: dict[str, Any] = {  # null clears the texts, and means "no change" elsewhere
        k: v
        for k, v in data.model_dump(exclude_unset=True).items()
        if v is not None or k in ("description", "cancellation_reason")
    }
    merged = {
        name: changes.get(name, getattr(appt, name))
        for name in ("robot_id", "practitioner_id", "nurse_id", "starts_at", "ends_at", "status")
    }
    if merged["ends_at"] <= merged["starts_at"]:
        raise RuleViolation("ends_at must be after starts_at", field="ends_at")
    await _check_people(db, merged["robot_id"], merged["practitioner_id"], merged["nurse_id"])
    if merged["status"] not in RELEASED_STATUSES:
        other = await find_overlap(
            db,
            Appointment.robot_id,
            merged["robot_id"],
            merged["starts_at"],
            merged["ends_at"],
            appt.id,
        )
        if other is not None:
            raise _robot_conflict(other)
    for key, value in changes.items():
        setattr(appt, key, value)
    await _flush_or_conflict(db, appt)
    warnings = [] if appt.status in RELEASED_STATUSES else await _warnings(db, appt)
    return appt, warnings
