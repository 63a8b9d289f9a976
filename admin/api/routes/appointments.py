"""Robot bookings: schedule, reschedule, cancel, list (admins book; others read their own)."""

from __future__ import annotations

import uuid
from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import select
from sqlalchemy.ext.asyncio import AsyncSession

from admin import bookings
from admin.api.paging import PageDep, fetch_page
from admin.schemas import (
    AppointmentBooked,
    AppointmentCreate,
    AppointmentPublic,
    AppointmentUpdate,
    BookingWarning,
    Instant,
    Page,
)
from shared.api.access import appointment_filter
from shared.api.deps import AdminDep, AuditDep, DbDep, PrincipalDep, audit_refusals
from shared.api.problems import problem_responses
from shared.db import Appointment, AppointmentStatus
from shared.db.audit import AuditAction
from shared.errors import NotFoundError


async def _appointment_patient(db: AsyncSession, appointment_id: uuid.UUID) -> uuid.UUID | None:
    """The patient of a booking (that a refusal is recorded under), if it exists."""
    return await db.scalar(select(Appointment.patient_id).where(Appointment.id == appointment_id))


router = APIRouter(
    prefix="/appointments",
    tags=["appointments"],
    responses=problem_responses(400, 401, 403, 422),
    # every 403 and 404 is audited as denied, under the booking's patient
    dependencies=[audit_refusals("Appointment", patient_of=_appointment_patient)],
)


def _booked(appt: Appointment, warnings: list[BookingWarning]) -> AppointmentBooked:
    return AppointmentBooked(
        **AppointmentPublic.model_validate(appt).model_dump(), warnings=warnings
    )


@router.post(
    "", status_code=201, response_model=AppointmentBooked, responses=problem_responses(409)
)
async def book_appointment(
    body: AppointmentCreate, db: DbDep, _: AdminDep, audit: AuditDep
) -> AppointmentBooked:
    """Book a robot. 409 names the booking it collides with; a physician or nurse already
    booked then is reported in ``warnings``."""
    appt, warnings = await bookings.book(db, body)
    await audit.record(
        AuditAction.create,
        "Appointment",
        appt.id,
        patient_id=appt.patient_id,
        detail={"warnings": [w.code for w in warnings]} if warnings else None,
    )
    await audit.commit()
    return _booked(appt, warnings)


@router.get("", response_model=Page[AppointmentPublic])
async def list_appointments(
    db: DbDep,
    principal: PrincipalDep,
    audit: AuditDep,
    page: PageDep,
    robot_id: uuid.UUID | None = None,
    patient_id: uuid.UUID | None = None,
    practitioner_id: uuid.UUID | None = None,
    nurse_id: uuid.UUID | None = None,
    status: AppointmentStatus | None = None,
    starts_after: Annotated[Instant | None, Query(alias="from")] = None,
    ends_before: Annotated[Instant | None, Query(alias="to")] = None,
) -> Page[AppointmentPublic]:
    """Bookings the caller may see, in time order, filtered."""
    query = select(Appointment).where(appointment_filter(principal))
    for column, value in (
        (Appointment.robot_id, robot_id),
        (Appointment.patient_id, patient_id),
        (Appointment.practitioner_id, practitioner_id),
        (Appointment.nurse_id, nurse_id),
        (Appointment.status, status),
    ):
        if value is not None:
            query = query.where(column == value)
    if starts_after is not None:
        query = query.where(Appointment.ends_at > starts_after)
    if ends_before is not None:
        query = query.where(Appointment.starts_at < ends_before)
    query = query.order_by(Appointment.starts_at, Appointment.id)
    rows, total = await fetch_page(db, query, page)
    await audit.record_listing(
        "Appointment", [(r.patient_id, r.id) for r in rows], patient_id=patient_id
    )
    await audit.commit()
    return page.wrap([AppointmentPublic.model_validate(r) for r in rows], total)


@router.get("/{appointment_id}", response_model=AppointmentPublic, responses=problem_responses(404))
async def read_appointment(
    appointment_id: uuid.UUID, db: DbDep, principal: PrincipalDep, audit: AuditDep
) -> Appointment:
    appt = await db.scalar(
        select(Appointment).where(Appointment.id == appointment_id, appointment_filter(principal))
    )
    if appt is None:
        raise NotFoundError("no such appointment among those you may see")
    await audit.record(AuditAction.read, "Appointment", appt.id, patient_id=appt.patient_id)
    await audit.commit()
    return appt


@router.patch(
    "/{appointment_id}", response_model=AppointmentBooked, responses=problem_responses(404, 409)
)
async def update_appointment(
    appointment_id: uuid.UUID, body: AppointmentUpdate, db: DbDep, _: AdminDep, audit: AuditDep
) -> AppointmentBooked:
    """Reschedule, reassign, or change status (``cancelled`` frees the robot)."""
    appt, warnings = await bookings.reschedule(db, appointment_id, body)
    await audit.record(
        AuditAction.update,
        "Appointment",
        appt.id,
        patient_id=appt.patient_id,
        detail={"fields": sorted(body.model_dump(exclude_unset=True))},
    )
    await audit.commit()
    return _booked(appt, warnings)
