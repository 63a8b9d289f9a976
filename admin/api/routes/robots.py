"""Robots: enrolment with device credentials, status, deactivation, and each robot's agenda."""

from __future__ import annotations

import secrets
import uuid
from typing import Annotated

from fastapi import APIRouter, Query
from sqlalchemy import or_, select
from sqlalchemy.exc import IntegrityError

from admin import signin
from admin.api.deps import CtxDep
from admin.api.paging import PageDep, fetch_page
from admin.schemas import (
    AppointmentPublic,
    Instant,
    Page,
    RobotCreate,
    RobotCredentials,
    RobotPublic,
    RobotUpdate,
)
from shared.api.access import appointment_filter, audit_denial
from shared.api.deps import AdminDep, AuditDep, DbDep, PrincipalDep
from shared.api.problems import problem_responses
from shared.db import Appointment, AppointmentStatus, Robot, RobotStatus, utcnow
from shared.db.audit import AuditAction
from shared.errors import AccessDenied, ConflictError, NotFoundError
from shared.security.envelope import seal

router = APIRouter(
    prefix="/robots", tags=["robots"], responses=problem_responses(400, 401, 403, 422)
)

DEVICE_KEY_BYTES = 32


def device_key_context(robot_id: uuid.UUID) -> bytes:
    """Associated data binding a sealed device key to its robot."""
    return b"robot-device-key:" + str(robot_id).encode()


async def _new_credentials(ctx: CtxDep, robot: Robot) -> tuple[str, bytes]:
    """Give ``robot`` a new secret and device key (stored hashed and sealed)."""
    secret = secrets.token_urlsafe(32)
    device_key = secrets.token_bytes(DEVICE_KEY_BYTES)
    robot.secret_hash = await ctx.passwords.hash_async(secret)
    robot.device_key_sealed = seal(ctx.keys.kek, device_key, device_key_context(robot.id))
    robot.credentials_rotated_at = utcnow()
    return secret, device_key


def _shown_once(robot: Robot, secret: str, device_key: bytes) -> RobotCredentials:
    """The response carrying the only copy of the credentials outside the robot."""
    return RobotCredentials(
        robot=RobotPublic.model_validate(robot),
        client_id=robot.serial_number,
        client_secret=secret,
        device_key_hex=device_key.hex(),
    )


@router.post("", status_code=201, response_model=RobotCredentials, responses=problem_responses(409))
async def enrol_robot(
    body: RobotCreate, db: DbDep, ctx: CtxDep, _: AdminDep, audit: AuditDep
) -> RobotCredentials:
    """Enrol a robot; its client secret and device key are returned once, here only."""
    robot = Robot(id=uuid.uuid4(), **body.model_dump(), status=RobotStatus.offline)
    secret, device_key = await _new_credentials(ctx, robot)
    db.add(robot)
    try:
        await db.flush()
    except IntegrityError as exc:
        raise ConflictError(
            f"serial number {body.serial_number!r} is enrolled already", field="serial_number"
        ) from exc
    await audit.record(AuditAction.create, "Device", robot.id)
    await audit.commit()
    return _shown_once(robot, secret, device_key)


@router.get("", response_model=Page[RobotPublic])
async def list_robots(
    db: DbDep,
    _: AdminDep,
    page: PageDep,
    status: RobotStatus | None = None,
    active: bool | None = None,
    q: Annotated[str | None, Query(max_length=100)] = None,
) -> Page[RobotPublic]:
    query = select(Robot).order_by(Robot.serial_number)
    if status is not None:
        query = query.where(Robot.status == status)
    if active is not None:
        query = query.where(Robot.active == active)
    if q:
        pattern = f"%{q}%"
        query = query.where(
            or_(Robot.serial_number.ilike(pattern), Robot.display_name.ilike(pattern))
        )
    rows, total = await fetch_page(db, query, page)
    return page.wrap([RobotPublic.model_validate(r) for r in rows], total)


async def _get(db: DbDep, robot_id: uuid.UUID) -> Robot:
    robot = await db.get(Robot, robot_id)
    if robot is None:
        raise NotFoundError("no such robot")
    return robot


@router.get("/{robot_id}", response_model=RobotPublic, responses=problem_responses(404))
async def read_robot(robot_id: uuid.UUID, db: DbDep, principal: PrincipalDep) -> Robot:
    """Admins read any robot; a robot reads itself."""
    if not (principal.is_admin or (principal.kind == "robot" and principal.id == robot_id)):
        raise AccessDenied("only admins or the robot itself read a robot's record")
    return await _get(db, robot_id)


@router.patch("/{robot_id}", response_model=RobotPublic, responses=problem_responses(404))
async def update_robot(
    robot_id: uuid.UUID, body: RobotUpdate, db: DbDep, _: AdminDep, audit: AuditDep
) -> Robot:
    """Change a robot; ``active: false`` deactivates it and ends its sign-ins."""
    robot = await _get(db, robot_id)
    changes = body.model_dump(exclude_unset=True, exclude_none=True)
    for key, value in changes.items():
        setattr(robot, key, value)
    if changes.get("active") is False:
        await signin.revoke_subject(db, robot.id)
    await audit.record(AuditAction.update, "Device", robot.id, detail={"fields": sorted(changes)})
    await audit.commit()
    return robot


@router.post(
    "/{robot_id}/credentials", response_model=RobotCredentials, responses=problem_responses(404)
)
async def rotate_credentials(
    robot_id: uuid.UUID, db: DbDep, ctx: CtxDep, _: AdminDep, audit: AuditDep
) -> RobotCredentials:
    """Issue a new client secret and device key; the old ones stop working now."""
    robot = await _get(db, robot_id)
    secret, device_key = await _new_credentials(ctx, robot)
    await signin.revoke_subject(db, robot.id)
    await audit.record(AuditAction.update, "Device", robot.id, detail={"credentials": "rotated"})
    await audit.commit()
    return _shown_once(robot, secret, device_key)


@router.get(
    "/{robot_id}/agenda", response_model=Page[AppointmentPublic], responses=problem_responses(404)
)
async def robot_agenda(
    robot_id: uuid.UUID,
    db: DbDep,
    principal: PrincipalDep,
    audit: AuditDep,
    page: PageDep,
    starts_after: Annotated[Instant | None, Query(alias="from")] = None,
    ends_before: Annotated[Instant | None, Query(alias="to")] = None,
    status: AppointmentStatus | None = None,
) -> Page[AppointmentPublic]:
    """A robot's bookings in time order. Admins read any agenda; a robot only its own."""
    if not (principal.is_admin or (principal.kind == "robot" and principal.id == robot_id)):
        await audit_denial(
            db,
            audit,
            AuditAction.read,
            "Appointment",
            None,
            None,
            detail={"robot_id": str(robot_id)},
        )
        raise AccessDenied("a robot's agenda is for admins and the robot itself")
    query = (
        select(Appointment)
        .where(Appointment.robot_id == robot_id, appointment_filter(principal))
        .order_by(Appointment.starts_at, Appointment.id)
    )
    if starts_after is not None:
        query = query.where(Appointment.ends_at > starts_after)
    if ends_before is not None:
        query = query.where(Appointment.starts_at < ends_before)
    if status is not None:
        query = query.where(Appointment.status == status)
    rows, total = await fetch_page(db, query, page)
    if not rows and principal.kind != "robot":  # an empty agenda, or no such robot?
        await _get(db, robot_id)
    await audit.record_listing(
        "Appointment", [(r.patient_id, r.id) for r in rows], detail={"robot_id": str(robot_id)}
    )
    await audit.commit()
    return page.wrap([AppointmentPublic.model_validate(r) for r in rows], total)
