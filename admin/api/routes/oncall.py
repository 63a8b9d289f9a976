"""The on-call roster (admins set it; staff read it) and the unscheduled encounters a robot
opens for whoever is on call (:mod:`admin.unscheduled`)."""

from __future__ import annotations

import uuid
from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import delete, select

from admin import unscheduled
from admin.api.paging import PageDep, fetch_page
from admin.schemas import (
    AppointmentPublic,
    Instant,
    OnCallCreate,
    OnCallPublic,
    Page,
    UnscheduledCreate,
    UnscheduledOpened,
)
from shared.api.deps import (
    ROBOT_ROLE,
    AdminDep,
    AuditDep,
    DbDep,
    Principal,
    StaffDep,
    audit_refusals,
    require,
)
from shared.api.problems import problem_responses
from shared.db import OnCallShift, Role, User
from shared.db.audit import AuditAction
from shared.errors import NotFoundError, RuleViolation

router = APIRouter(
    prefix="/on-call", tags=["on-call"], responses=problem_responses(400, 401, 403, 422)
)
RobotDep = Annotated[Principal, require(ROBOT_ROLE)]


def _public(shift: OnCallShift, role: Role | None) -> OnCallPublic:
    return OnCallPublic.model_validate(shift).model_copy(update={"role": role})


@router.post("", status_code=201, response_model=OnCallPublic)
async def set_on_call(
    body: OnCallCreate, db: DbDep, principal: AdminDep, audit: AuditDep
) -> OnCallPublic:
    """Put a physician or nurse on call for ``[starts_at, ends_at)``."""
    user = await db.get(User, body.user_id)
    if user is None or not user.active or user.role not in (Role.physician, Role.nurse):
        raise RuleViolation("user_id does not name an active physician or nurse", field="user_id")
    shift = OnCallShift(id=uuid.uuid4(), created_by_id=principal.id, **body.model_dump())
    db.add(shift)
    await db.flush()
    await audit.record(
        AuditAction.create,
        "OnCallShift",
        shift.id,
        detail={"user_id": str(user.id), "role": user.role.value},
    )
    await audit.commit()
    return _public(shift, user.role)


@router.get("", response_model=Page[OnCallPublic])
async def list_on_call(
    db: DbDep,
    _: StaffDep,
    page: PageDep,
    at: Annotated[Instant | None, Query(description="only the shifts covering this instant")] = (
        None
    ),
    user_id: uuid.UUID | None = None,
) -> Page[OnCallPublic]:
    """The roster in time order (no patient data: not audited as a read)."""
    query = select(OnCallShift)
    if at is not None:
        query = query.where(OnCallShift.starts_at <= at, OnCallShift.ends_at > at)
    if user_id is not None:
        query = query.where(OnCallShift.user_id == user_id)
    rows, total = await fetch_page(db, query.order_by(OnCallShift.starts_at, OnCallShift.id), page)
    found = await db.execute(
        select(User.id, User.role).where(User.id.in_({s.user_id for s in rows}))
    )
    roles: dict[uuid.UUID, Role] = {row[0]: row[1] for row in found.all()}
    return page.wrap([_public(s, roles.get(s.user_id)) for s in rows], total)


@router.delete("/{shift_id}", status_code=204, responses=problem_responses(404))
async def remove_on_call(shift_id: uuid.UUID, db: DbDep, _: AdminDep, audit: AuditDep) -> None:
    """Take a shift off the roster (encounters already opened keep their physician)."""
    result = await db.execute(delete(OnCallShift).where(OnCallShift.id == shift_id))
    if not getattr(result, "rowcount", 0):
        raise NotFoundError("no such on-call shift")
    await audit.record(AuditAction.delete, "OnCallShift", shift_id)
    await audit.commit()


encounters = APIRouter(
    prefix="/unscheduled-encounters",
    tags=["appointments"],
    responses=problem_responses(400, 401, 403, 422),
    dependencies=[audit_refusals("Appointment")],
)


@encounters.post(
    "", status_code=201, response_model=UnscheduledOpened, responses=problem_responses(409)
)
async def open_unscheduled(
    body: UnscheduledCreate, db: DbDep, robot: RobotDep, audit: AuditDep
) -> UnscheduledOpened:
    """A robot (a mobile unit) opens a visit with no booking, now: booked for the physician
    on call, escorted by the nurse on call, for the patient of ``patient_identifier`` (the
    MRN) or, without it, a new patient record flagged ``unknown``. The physician joins the
    patient's care team. The answer is the booking (the agenda's shape): the robot runs it as
    any booked visit. 409: nobody on call, or the robot booked now."""
    appt, patient, joined = await unscheduled.open_encounter(db, robot.id, body)
    if patient.unknown and body.patient_identifier is None:
        await audit.record(
            AuditAction.create,
            "Patient",
            patient.id,
            patient_id=patient.id,
            detail={"unknown": True, "unscheduled": True},
        )
    if joined:
        await audit.record(
            AuditAction.create,
            "CareTeam",
            appt.practitioner_id,
            patient_id=patient.id,
            detail={"on_call": True},
        )
    await audit.record(
        AuditAction.create,
        "Appointment",
        appt.id,
        patient_id=patient.id,
        detail={
            "unscheduled": True,
            "identified": body.patient_identifier is not None,
            "practitioner_id": str(appt.practitioner_id),
            "nurse_id": str(appt.nurse_id),
        },
    )
    await audit.commit()
    return UnscheduledOpened(
        **AppointmentPublic.model_validate(appt).model_dump(),
        patient_identifier=patient.identifier,
        patient_unknown=patient.unknown,
    )
