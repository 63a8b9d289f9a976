"""Visits (FHIR Encounter): record, list, read, and the physicians' comments.

Comments are append-only: each write is a new version (author, time, break-glass flag),
``comments`` shows the newest, ``GET /visits/{id}/comments`` the whole history.
"""

from __future__ import annotations

import uuid
from collections.abc import Sequence
from typing import Annotated, TypeVar

from fastapi import APIRouter, Query
from sqlalchemy import func, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.ext.asyncio import AsyncSession
from sqlalchemy.orm.attributes import set_committed_value

from admin.api.paging import PageDep, fetch_page
from admin.schemas import (
    DistanceMeasurementPublic,
    Instant,
    Page,
    VisitCommentCreate,
    VisitCommentPublic,
    VisitCreate,
    VisitPublic,
    VisitUpdate,
    WoundMeasurementPublic,
)
from admin.visits import visit_public
from shared.api.access import check_patient, sees_comments, visit_filter
from shared.api.deps import (
    AdminDep,
    AuditDep,
    AuditRecorder,
    ClinicianDep,
    DbDep,
    Principal,
    PrincipalDep,
    StaffDep,
    audit_refusals,
)
from shared.api.problems import problem_responses
from shared.db import (
    Appointment,
    DistanceMeasurement,
    Encounter,
    EncounterStatus,
    Patient,
    Robot,
    Role,
    User,
    WoundMeasurement,
)
from shared.db.audit import AuditAction
from shared.db.encounters import EncounterComment
from shared.errors import AccessDenied, ConflictError, NotFoundError, RuleViolation
from shared.records.bodies import DistanceCreate, WoundMeasurementCreate, region_rows
from shared.records.progress import stored_prediction


async def _visit_patient(db: AsyncSession, visit_id: uuid.UUID) -> uuid.UUID | None:
    """The patient of a visit (that a refusal is recorded under), if the visit exists."""
    return await db.scalar(select(Encounter.patient_id).where(Encounter.id == visit_id))


router = APIRouter(
    prefix="/visits",
    tags=["visits"],
    responses=problem_responses(400, 401, 403, 422),
    # every 403 and 404 is audited as denied, under the visit's patient
    dependencies=[audit_refusals("Encounter", patient_of=_visit_patient)],
)


@router.post("", status_code=201, response_model=VisitPublic)
async def create_visit(
    body: VisitCreate, db: DbDep, principal: AdminDep, audit: AuditDep
) -> VisitPublic:
    """Record a visit (from an appointment or unscheduled)."""
    if await db.get(Robot, body.robot_id) is None:
        raise RuleViolation("robot_id does not name a robot", field="robot_id")
    if await db.get(Patient, body.patient_id) is None:
        raise RuleViolation("patient_id does not name a patient", field="patient_id")
    for field, role in (("practitioner_id", Role.physician), ("nurse_id", Role.nurse)):
        user = await db.get(User, getattr(body, field))
        if user is None or user.role != role:
            raise RuleViolation(f"{field} does not name a {role.value}", field=field)
    if body.appointment_id is not None:
        appt = await db.get(Appointment, body.appointment_id)
        if appt is None or appt.patient_id != body.patient_id:
            raise RuleViolation(
                "appointment_id does not name this patient's appointment", field="appointment_id"
            )
    visit = Encounter(id=uuid.uuid4(), **body.model_dump())
    db.add(visit)
    await db.flush()
    set_committed_value(visit, "comments", None)  # a new visit has none (no query)
    await audit.record(AuditAction.create, "Encounter", visit.id, patient_id=visit.patient_id)
    await audit.commit()
    return visit_public(visit, sees_comments(principal))


@router.get("", response_model=Page[VisitPublic])
async def list_visits(
    db: DbDep,
    principal: StaffDep,
    audit: AuditDep,
    page: PageDep,
    patient_id: uuid.UUID | None = None,
    robot_id: uuid.UUID | None = None,
    practitioner_id: uuid.UUID | None = None,
    nurse_id: uuid.UUID | None = None,
    status: EncounterStatus | None = None,
    starts_after: Annotated[Instant | None, Query(alias="from")] = None,
    ends_before: Annotated[Instant | None, Query(alias="to")] = None,
) -> Page[VisitPublic]:
    """Visits the caller may see, newest first: a nurse sees those she escorts."""
    query = select(Encounter).where(visit_filter(principal))
    for column, value in (
        (Encounter.patient_id, patient_id),
        (Encounter.robot_id, robot_id),
        (Encounter.practitioner_id, practitioner_id),
        (Encounter.nurse_id, nurse_id),
        (Encounter.status, status),
    ):
        if value is not None:
            query = query.where(column == value)
    if starts_after is not None:
        query = query.where(Encounter.period_start >= starts_after)
    if ends_before is not None:
        query = query.where(Encounter.period_start < ends_before)
    query = query.order_by(Encounter.period_start.desc(), Encounter.id)
    rows, total = await fetch_page(db, query, page)
    await audit.record_listing(
        "Encounter", [(r.patient_id, r.id) for r in rows], patient_id=patient_id
    )
    await audit.commit()
    show = sees_comments(principal)
    return page.wrap([visit_public(r, show) for r in rows], total)


async def _visible(
    db: DbDep,
    principal: PrincipalDep,
    audit: AuditDep,
    visit_id: uuid.UUID,
    action: AuditAction = AuditAction.read,
) -> tuple[Encounter, bool]:
    """The visit if the caller may see it, and whether only under break-glass.

    A refusal is audited as ``denied`` (``action``), under the visit's patient: here for a
    physician outside the care team (403), by the router for the 404s.
    """
    visit = await db.scalar(
        select(Encounter).where(Encounter.id == visit_id, visit_filter(principal))
    )
    if visit is not None:
        return visit, False
    if principal.role == Role.physician:  # maybe under a break-glass grant
        visit = await db.get(Encounter, visit_id)
        if visit is not None:
            grant = await check_patient(
                db, audit, principal, visit.patient_id, action=action, entity_type="Encounter"
            )
            return visit, grant.break_glass
    raise NotFoundError("no such visit among those you may see")


@router.get("/{visit_id}", response_model=VisitPublic, responses=problem_responses(404))
async def read_visit(
    visit_id: uuid.UUID, db: DbDep, principal: StaffDep, audit: AuditDep
) -> VisitPublic:
    visit, flagged = await _visible(db, principal, audit, visit_id)
    await audit.record(
        AuditAction.read, "Encounter", visit.id, patient_id=visit.patient_id, break_glass=flagged
    )
    await audit.commit()
    return visit_public(visit, sees_comments(principal))


async def _add_comment(
    db: AsyncSession, visit: Encounter, author_id: uuid.UUID, body: str, flagged: bool
) -> EncounterComment:
    """Append the next version of ``visit``'s comments (the visit shows it from now on)."""
    latest = await db.scalar(
        select(func.max(EncounterComment.version)).where(EncounterComment.encounter_id == visit.id)
    )
    comment = EncounterComment(
        id=uuid.uuid4(),
        encounter_id=visit.id,
        version=(latest or 0) + 1,
        author_id=author_id,
        body=body,
        break_glass=flagged,
    )
    db.add(comment)
    try:
        await db.flush()
    except IntegrityError as exc:  # PostgreSQL: another version got this number first
        raise ConflictError("the comments changed meanwhile; read them and write again") from exc
    return comment


@router.patch("/{visit_id}", response_model=VisitPublic, responses=problem_responses(404))
async def update_visit(
    visit_id: uuid.UUID,
    body: VisitUpdate,
    db: DbDep,
    principal: PrincipalDep,
    audit: AuditDep,
) -> VisitPublic:
    """Physicians write ``comments`` (a new version: the history keeps the earlier ones;
    null is refused); admins change status, start and duration."""
    changes = body.model_dump(exclude_unset=True)
    if principal.role == Role.physician:
        if set(changes) - {"comments"}:
            raise AccessDenied("physicians change only the comments of a visit")
    elif principal.role == Role.admin:
        if "comments" in changes:
            raise AccessDenied("only physicians write visit comments")
    else:
        raise AccessDenied("this operation needs the role admin or physician")
    if "comments" in changes and changes["comments"] is None:
        raise RuleViolation(
            "comments are append-only: send the new text (earlier versions stay in the history)",
            field="comments",
        )
    visit, flagged = await _visible(db, principal, audit, visit_id, AuditAction.update)
    detail: dict[str, object] = {"fields": sorted(changes)}
    for key, value in changes.items():
        if key == "comments":
            comment = await _add_comment(db, visit, principal.id, value, flagged)
            detail["comment_version"] = comment.version
        elif value is not None or key == "duration_s":  # null: no change
            setattr(visit, key, value)
    await db.flush()
    await db.refresh(visit, attribute_names=["comments"])  # the newest version, as stored
    await audit.record(
        AuditAction.update,
        "Encounter",
        visit.id,
        patient_id=visit.patient_id,
        break_glass=flagged,
        detail=detail,
    )
    await audit.commit()
    return visit_public(visit, sees_comments(principal))


@router.get(
    "/{visit_id}/comments",
    response_model=list[VisitCommentPublic],
    responses=problem_responses(404),
)
async def list_comments(
    visit_id: uuid.UUID, db: DbDep, principal: PrincipalDep, audit: AuditDep
) -> list[EncounterComment]:
    """Every version of the visit's comments, oldest first (physicians who may see it)."""
    if not sees_comments(principal):
        raise AccessDenied("visit comments are for physicians")
    visit, flagged = await _visible(db, principal, audit, visit_id)
    rows = list(
        (
            await db.scalars(
                select(EncounterComment)
                .where(EncounterComment.encounter_id == visit.id)
                .order_by(EncounterComment.version)
            )
        ).all()
    )
    await audit.record(
        AuditAction.read,
        "EncounterComment",
        None,
        patient_id=visit.patient_id,
        break_glass=flagged,
        detail={"visit": str(visit.id), "count": len(rows)},
    )
    await audit.commit()
    return rows


@router.post(
    "/{visit_id}/comments",
    status_code=201,
    response_model=VisitCommentPublic,
    responses=problem_responses(404, 409),
)
async def add_comment(
    visit_id: uuid.UUID,
    body: VisitCommentCreate,
    db: DbDep,
    principal: PrincipalDep,
    audit: AuditDep,
) -> EncounterComment:
    """Write a new version of the visit's comments (physicians who may see it)."""
    if not sees_comments(principal):
        raise AccessDenied("only physicians write visit comments")
    visit, flagged = await _visible(db, principal, audit, visit_id, AuditAction.create)
    comment = await _add_comment(db, visit, principal.id, body.body, flagged)
    await audit.record(
        AuditAction.create,
        "EncounterComment",
        comment.id,
        patient_id=visit.patient_id,
        break_glass=flagged,
        detail={"visit": str(visit.id), "version": comment.version},
    )
    await audit.commit()
    return comment


async def _measuring_visit(
    db: AsyncSession, principal: Principal, audit: AuditRecorder, visit_id: uuid.UUID, what: str
) -> tuple[Encounter, bool]:
    """The visit a measurement is recorded for: the robot's own, or one a physician or nurse
    may see (an admin schedules, but does not measure)."""
    if principal.kind == "robot":
        visit = await db.get(Encounter, visit_id)
        if visit is None or visit.robot_id != principal.id:
            raise NotFoundError("no such visit among this robot's")
        return visit, False
    if principal.role in (Role.physician, Role.nurse):
        return await _visible(db, principal, audit, visit_id, AuditAction.create)
    raise AccessDenied(f"{what} come from the visit's robot, physician or nurse")


@router.post(
    "/{visit_id}/wound-measurements",
    status_code=201,
    response_model=WoundMeasurementPublic,
    responses=problem_responses(404),
)
async def add_wound_measurement(
    visit_id: uuid.UUID,
    body: WoundMeasurementCreate,
    db: DbDep,
    principal: PrincipalDep,
    audit: AuditDep,
) -> WoundMeasurementPublic:
    """Record a wound analysis: by the visit's robot, or a physician or nurse who may see
    the visit (an admin schedules, but does not measure)."""
    visit, flagged = await _measuring_visit(db, principal, audit, visit_id, "wound measurements")
    data = body.model_dump()
    data["infected_regions"] = region_rows(body.infected_regions)
    row = WoundMeasurement(id=uuid.uuid4(), encounter_id=visit.id, **data)
    db.add(row)
    await db.flush()
    row.prediction = await stored_prediction(db, visit.patient_id, row)
    await db.flush()
    await audit.record(
        AuditAction.create,
        "WoundMeasurement",
        row.id,
        patient_id=visit.patient_id,
        break_glass=flagged,
    )
    await audit.commit()
    return WoundMeasurementPublic.model_validate(row)


@router.get(
    "/{visit_id}/wound-measurements",
    response_model=list[WoundMeasurementPublic],
    responses=problem_responses(404),
)
async def list_wound_measurements(
    visit_id: uuid.UUID, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> list[WoundMeasurementPublic]:
    """A visit's wound measurements, oldest first (physicians and nurses who may see it)."""
    rows = await _measurements(db, principal, audit, visit_id, WoundMeasurement)
    return [WoundMeasurementPublic.model_validate(r) for r in rows]


@router.post(
    "/{visit_id}/distance-measurements",
    status_code=201,
    response_model=DistanceMeasurementPublic,
    responses=problem_responses(404),
)
async def add_distance_measurement(
    visit_id: uuid.UUID,
    body: DistanceCreate,
    db: DbDep,
    principal: PrincipalDep,
    audit: AuditDep,
) -> DistanceMeasurementPublic:
    """Record a laser distance (``telemed vision measure``'s JSON: distance, per-camera
    values, interval, confidence, method, estimator and the estimators' spread), with the
    wound measurements' rules: by the visit's robot, or a physician or nurse who may see it."""
    visit, flagged = await _measuring_visit(db, principal, audit, visit_id, "distances")
    low, high = body.interval_mm if body.interval_mm else (None, None)
    row = DistanceMeasurement(
        id=uuid.uuid4(),
        encounter_id=visit.id,
        measured_at=body.measured_at,
        distance_mm=body.distance_mm,
        interval_low_mm=low,
        interval_high_mm=high,
        confidence=body.confidence,
        method=body.method,
        per_camera_mm=body.per_camera_mm,
        estimator=body.estimator,
        spread_mm=body.spread_mm,
    )
    db.add(row)
    await db.flush()
    await audit.record(
        AuditAction.create,
        "DistanceMeasurement",
        row.id,
        patient_id=visit.patient_id,
        break_glass=flagged,
    )
    await audit.commit()
    return DistanceMeasurementPublic.model_validate(row)


@router.get(
    "/{visit_id}/distance-measurements",
    response_model=list[DistanceMeasurementPublic],
    responses=problem_responses(404),
)
async def list_distance_measurements(
    visit_id: uuid.UUID, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> list[DistanceMeasurementPublic]:
    """A visit's distance measurements, oldest first (physicians and nurses who may see it)."""
    rows = await _measurements(db, principal, audit, visit_id, DistanceMeasurement)
    return [DistanceMeasurementPublic.model_validate(r) for r in rows]


_Measurement = TypeVar("_Measurement", WoundMeasurement, DistanceMeasurement)


async def _measurements(
    db: DbDep,
    principal: PrincipalDep,
    audit: AuditDep,
    visit_id: uuid.UUID,
    model: type[_Measurement],
) -> Sequence[_Measurement]:
    """A visit's measurements of one kind, oldest first, the read audited with the patient."""
    visit, flagged = await _visible(db, principal, audit, visit_id)
    rows = (
        await db.scalars(
            select(model)
            .where(model.encounter_id == visit.id)
            .order_by(model.measured_at, model.id)
        )
    ).all()
    await audit.record(
        AuditAction.read,
        model.__name__,
        None,
        patient_id=visit.patient_id,
        break_glass=flagged,
        detail={"visit": str(visit.id), "count": len(rows)},
    )
    await audit.commit()
    return rows
