"""The records API for the care team: a visit's media, measurements and decoded frames.

Only physicians and nurses reach these routes (admins manage records but do not view
clinical media; robots upload, never read: both 403). A visit the caller may not see is
404, decided by :func:`shared.api.access.visit_filter` as the admin service's
``GET /visits/{id}`` does (a physician outside the care team reaches it only under a live
break-glass grant, flagged in the audit trail; any other refusal of an existing visit is
audited as denied). Every access is audited with the patient's id.

==================================================  ==========================================
route                                               answer
==================================================  ==========================================
``GET /visits/{id}``                                the visit, its streams, its measurements
``GET /visits/{id}/manifest``                       the ``telemed server manifest`` JSON
``GET /visits/{id}/streams/{s}/frames/{k}``         one decoded frame: RGB PNG (default) or
                                                    one-frame y4m (``Accept:
                                                    video/x-yuv4mpeg`` or ``?format=y4m``)
``GET /visits/{id}/streams/{s}/frames?at=TIME``     the frame shown at TIME (the latest
                                                    captured at or before it), as above
``GET /visits/{id}/streams/{s}/frames/{k}/roi.png`` the exact-ROI mask (255 exact, 0 else)
``GET /visits/{id}/streams/{s}/units/{k}``          the raw access unit
==================================================  ==========================================

Stored media that fails its integrity check is never decoded or sent: the answer is a 500
problem of type ``urn:telemed:problem:integrity``.
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import Sequence
from datetime import UTC, datetime
from typing import Annotated, Any, Literal, TypeVar

from fastapi import APIRouter, Header, Path, Query, Request, Response
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import case, exists, func, select

from file_server import bedside, frames
from file_server.context import ServerContext
from file_server.manifest import STREAM_ORDER, iso, visit_manifest
from file_server.storage.base import IntegrityError
from shared.api.access import audit_denial, live_break_glass, visit_filter
from shared.api.deps import AuditDep, AuditRecorder, ClinicianDep, DbDep, Principal
from shared.api.problems import problem_responses
from shared.db import (
    DistanceMeasurement,
    Encounter,
    MediaFrame,
    MediaSegment,
    Role,
    SensorReading,
    WoundMeasurement,
)
from shared.db.audit import AuditAction, AuditOutcome
from shared.errors import (
    AccessDenied,
    ConflictError,
    NotFoundError,
    RuleViolation,
    TelemedError,
)
from shared.protocol import control as msg

log = logging.getLogger(__name__)

router = APIRouter(tags=["records"], responses=problem_responses(401, 403, 404, 422))

#: The audit trail's entity type of every access here.
ENTITY = "Media"
#: The media type of a YUV4MPEG2 frame.
Y4M_MEDIA_TYPE = "video/x-yuv4mpeg"
#: Frame rates a measured rate snaps to (the nearest, within 0.5 %).
_COMMON_RATES = (5.0, 10.0, 15.0, 24000 / 1001, 24.0, 25.0, 30000 / 1001, 30.0, 50.0,
                 60000 / 1001, 60.0)  # fmt: skip

Camera = Literal["camera-1", "camera-2", "camera-3", "camera-4"]
AnyStream = Literal["camera-1", "camera-2", "camera-3", "camera-4", "audio", "sensors"]
VisitId = Annotated[uuid.UUID, Path(description="the visit (encounter) id")]
Index = Annotated[int, Path(ge=0, le=2**62, description="the manifest's frame index")]


class MediaIntegrityError(TelemedError):
    """Stored media failed its integrity check (missing, altered or not what was indexed)."""

    status = 500
    title = "Stored media failed its integrity check"
    slug = "integrity"


# --- bodies ------------------------------------------------------------------------------


class BedsideView(BaseModel):
    """How the patient was confirmed at the bedside before capture."""

    method: Literal["qr", "screen", "none"] = Field(
        description="qr: the wristband's code; screen: on the robot's screen; none: not confirmed"
    )
    confirmed_by: uuid.UUID | None = Field(description="the booking's nurse (null for none)")
    confirmed_at: str | None = Field(description="server clock, UTC (null for none)")


class VisitSummary(BaseModel):
    """Who and when of one visit."""

    id: uuid.UUID
    patient_id: uuid.UUID
    practitioner_id: uuid.UUID
    nurse_id: uuid.UUID
    robot_id: uuid.UUID
    status: str
    period_start: str
    duration_s: float | None
    appointment_id: uuid.UUID | None
    bedside: BedsideView | None = Field(
        default=None, description="the bedside confirmation (null: not opened by a robot)"
    )


class StreamSummary(BaseModel):
    """What the server holds of one stream (indices are the manifest's)."""

    stream: str
    frames: int
    first_index: int
    last_index: int
    key_frames: int
    started_at: str
    ended_at: str


class DistanceView(BaseModel):
    """One laser distance measurement (mm) with its tolerance interval."""

    measured_at: str
    distance_mm: float
    interval_mm: list[float | None]
    confidence: float | None
    method: str
    estimator: str | None = Field(default=None, description="law-of-sines, closest-approach, ...")
    spread_mm: float | None = Field(default=None, description="the estimators' largest difference")


class WoundView(BaseModel):
    """One wound measurement (mm, mm^2, fractions)."""

    id: uuid.UUID
    measured_at: str
    area_mm2: float
    projected_area_mm2: float | None
    length_mm: float | None
    width_mm: float | None
    perimeter_mm: float | None
    redness: float | None
    periwound_delta_a: float | None
    infection_grade: int | None
    tissue_fractions: dict[str, float] | None
    infected_regions: list[dict[str, Any]] | None
    method: str
    drawn_by_id: uuid.UUID | None


class SensorView(BaseModel):
    """One patient-network sensor value (UCUM unit)."""

    measured_at: str
    code: str
    value: float
    unit: str
    source: str | None


class VisitView(BaseModel):
    """``GET /visits/{id}``: the visit, its streams, its measurements, the previous visit."""

    visit: VisitSummary
    streams: list[StreamSummary]
    distance: list[DistanceView]
    wound: list[WoundView]
    sensors: list[SensorView]
    previous_visit: uuid.UUID | None


# --- access ------------------------------------------------------------------------------


def _ctx(request: Request) -> ServerContext:
    ctx: ServerContext = request.app.state.ctx
    return ctx


async def _visible(
    db: DbDep, principal: Principal, audit: AuditRecorder, visit_id: uuid.UUID
) -> tuple[Encounter, bool, str | None]:
    """The visit if the caller may see it: (visit, under break-glass, the grant's reason).

    Raises
    ------
    NotFoundError
        No such visit, or one the caller may not see (that refusal is audited as denied).
    """
    visit = await db.scalar(
        select(Encounter).where(Encounter.id == visit_id, visit_filter(principal))
    )
    if visit is not None:
        return visit, False, None
    visit = await db.get(Encounter, visit_id)
    if visit is not None:
        if principal.role == Role.physician:
            grant = await live_break_glass(db, principal.id, visit.patient_id)
            if grant is not None:
                return visit, True, grant.reason
        await audit_denial(db, audit, AuditAction.read, ENTITY, visit.id, visit.patient_id)
    raise NotFoundError("no such visit among those you may see")


async def _record(
    audit: AuditRecorder,
    visit: Encounter,
    flagged: bool,
    reason: str | None,
    **detail: Any,
) -> None:
    """Audit one successful read of the visit's media and commit the request."""
    await audit.record(
        AuditAction.read,
        ENTITY,
        visit.id,
        patient_id=visit.patient_id,
        break_glass=flagged,
        reason=reason,
        detail=detail,
    )
    await audit.commit()


async def _integrity_failure(
    audit: AuditRecorder, visit: Encounter, exc: IntegrityError, **detail: Any
) -> MediaIntegrityError:
    """Log and audit (outcome ``failure``) a damaged object; the error to raise."""
    visit_id, patient_id = visit.id, visit.patient_id  # the rollback expires ``visit``
    log.error("integrity failure reading visit %s %s: %s", visit_id, detail, exc)
    await audit.db.rollback()
    await audit.record(
        AuditAction.read,
        ENTITY,
        visit_id,
        patient_id=patient_id,
        outcome=AuditOutcome.failure,
        detail={**detail, "integrity": str(exc)[:200]},
    )
    await audit.commit()
    return MediaIntegrityError(f"stored media failed its integrity check and was not served: {exc}")


# --- the visit ---------------------------------------------------------------------------


async def _streams(db: DbDep, visit_id: uuid.UUID) -> list[StreamSummary]:
    rows = await db.execute(
        select(
            MediaFrame.stream,
            func.count(),
            func.min(MediaFrame.frame_index),
            func.max(MediaFrame.frame_index),
            func.sum(case((MediaFrame.is_keyframe, 1), else_=0)),
            func.min(MediaFrame.captured_at),
            func.max(MediaFrame.captured_at),
        )
        .where(MediaFrame.encounter_id == visit_id)
        .group_by(MediaFrame.stream)
    )
    order = {s: i for i, s in enumerate(STREAM_ORDER)}
    out = [
        StreamSummary(
            stream=stream,
            frames=int(n),
            first_index=int(lo),
            last_index=int(hi),
            key_frames=int(keys or 0),
            started_at=iso(start),
            ended_at=iso(end),
        )
        for stream, n, lo, hi, keys, start, end in rows
    ]
    return sorted(out, key=lambda s: (order.get(s.stream, 99), s.stream))


async def _previous_visit(
    db: DbDep, principal: Principal, visit: Encounter, flagged: bool
) -> uuid.UUID | None:
    """The same patient's latest earlier visit that has media (and the caller may see)."""
    query = select(Encounter.id).where(
        Encounter.patient_id == visit.patient_id,
        Encounter.period_start < visit.period_start,
        exists().where(MediaSegment.encounter_id == Encounter.id),
    )
    if not flagged:
        query = query.where(visit_filter(principal))
    found: uuid.UUID | None = await db.scalar(
        query.order_by(Encounter.period_start.desc(), Encounter.id).limit(1)
    )
    return found


M = TypeVar("M", DistanceMeasurement, WoundMeasurement, SensorReading)


async def _measurements(db: DbDep, model: type[M], visit_id: uuid.UUID) -> Sequence[M]:
    """A visit's rows of one measurement table, in time order."""
    query = (
        select(model).where(model.encounter_id == visit_id).order_by(model.measured_at, model.id)
    )
    return (await db.scalars(query)).all()


@router.get("/visits/{visit_id}", response_model=VisitView)
async def read_visit(
    visit_id: VisitId, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> VisitView:
    """The visit, what it holds per stream, its distance, wound and sensor measurements,
    and the same patient's previous visit with media (``null`` if none)."""
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    view = await visit_view(db, principal, visit, flagged)
    await _record(audit, visit, flagged, reason, view="visit")
    return view


async def visit_view(db: DbDep, principal: Principal, visit: Encounter, flagged: bool) -> VisitView:
    """The ``GET /visits/{id}`` body of a visit the caller may see (nothing audited here)."""
    distances = await _measurements(db, DistanceMeasurement, visit.id)
    wounds = await _measurements(db, WoundMeasurement, visit.id)
    sensors = await _measurements(db, SensorReading, visit.id)
    return VisitView(
        visit=VisitSummary(
            id=visit.id,
            patient_id=visit.patient_id,
            practitioner_id=visit.practitioner_id,
            nurse_id=visit.nurse_id,
            robot_id=visit.robot_id,
            status=visit.status.value,
            period_start=iso(visit.period_start),
            duration_s=visit.duration_s,
            appointment_id=visit.appointment_id,
            bedside=bedside.view(visit),
        ),
        streams=await _streams(db, visit.id),
        distance=[
            DistanceView(
                measured_at=iso(d.measured_at),
                distance_mm=d.distance_mm,
                interval_mm=[d.interval_low_mm, d.interval_high_mm],
                confidence=d.confidence,
                method=d.method,
                estimator=d.estimator,
                spread_mm=d.spread_mm,
            )
            for d in distances
        ],
        wound=[
            WoundView(
                id=w.id,
                measured_at=iso(w.measured_at),
                area_mm2=w.area_mm2,
                projected_area_mm2=w.projected_area_mm2,
                length_mm=w.length_mm,
                width_mm=w.width_mm,
                perimeter_mm=w.perimeter_mm,
                redness=w.redness,
                periwound_delta_a=w.periwound_delta_a,
                infection_grade=w.infection_grade,
                tissue_fractions=w.tissue_fractions,
                infected_regions=w.infected_regions,
                method=w.method,
                drawn_by_id=w.drawn_by_id,
            )
            for w in wounds
        ],
        sensors=[
            SensorView(
                measured_at=iso(s.measured_at),
                code=s.code,
                value=s.value,
                unit=s.unit,
                source=s.source,
            )
            for s in sensors
        ],
        previous_visit=await _previous_visit(db, principal, visit, flagged),
    )


@router.get("/visits/{visit_id}/manifest")
async def read_manifest(
    visit_id: VisitId, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> dict[str, Any]:
    """``{"visit": ID, "streams": [{"stream", "frames": [{"index", "captured_at", "key",
    "sha256"}]}]}``: what the server holds, frames by index (``telemed server manifest``)."""
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    manifest = await visit_manifest(db, visit.id)
    await _record(audit, visit, flagged, reason, view="manifest")
    return manifest


# --- frames ------------------------------------------------------------------------------


async def _stream_rate(db: DbDep, visit_id: uuid.UUID, stream: str) -> float:
    """The stream's frame rate from its capture times (30 when it cannot be told)."""
    row = (
        await db.execute(
            select(
                func.count(),
                func.min(MediaFrame.frame_index),
                func.max(MediaFrame.frame_index),
                func.min(MediaFrame.captured_at),
                func.max(MediaFrame.captured_at),
            ).where(MediaFrame.encounter_id == visit_id, MediaFrame.stream == stream)
        )
    ).one()
    n, lo, hi, first, last = row
    if not n or n < 2 or not isinstance(first, datetime) or not isinstance(last, datetime):
        return 30.0
    seconds = (last - first).total_seconds()
    if seconds <= 0 or hi <= lo:
        return 30.0
    fps = (hi - lo) / seconds
    nearest = min(_COMMON_RATES, key=lambda rate: abs(fps - rate))
    if abs(fps - nearest) <= 0.005 * nearest:
        return nearest
    return float(max(1, round(fps)))


async def _decoded(
    request: Request,
    db: DbDep,
    principal: Principal,
    audit: AuditRecorder,
    visit_id: uuid.UUID,
    stream: str,
    index: int,
    view: str,
) -> tuple[Encounter, bool, str | None, frames.DecodedFrame]:
    ctx = _ctx(request)
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    cache: frames.FrameCache | None = getattr(request.app.state, "decoded_frames", None)
    if cache is None:
        cache = request.app.state.decoded_frames = frames.FrameCache()
    frame = cache.get(visit.id, stream, index)
    if frame is not None:
        return visit, flagged, reason, frame
    decoders: frames.DecoderCache | None = getattr(request.app.state, "decoders", None)
    if decoders is None:
        decoders = request.app.state.decoders = frames.DecoderCache()
    try:
        frame = await frames.decode_frame(
            db, ctx.store, ctx.keys.kek, visit.id, stream, index, decoders
        )
    except IntegrityError as exc:
        raise await _integrity_failure(
            audit, visit, exc, view=view, stream=stream, index=index
        ) from exc
    cache.put(visit.id, stream, index, frame)
    return visit, flagged, reason, frame


def _frame_headers(frame: frames.DecodedFrame, index: int) -> dict[str, str]:
    return {
        "X-Roi-Exact": "true" if frame.exact else "false",
        "X-Captured-At": iso(frame.captured_at),
        "X-Frame-Index": str(index),
        "X-Key-Index": str(frame.key_index),
        "Cache-Control": "no-store",
    }


@router.get(
    "/visits/{visit_id}/streams/{stream}/frames/{index}",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}, Y4M_MEDIA_TYPE: {}}, "description": "the frame"},
        **problem_responses(409, 500),
    },
)
async def read_frame(
    request: Request,
    visit_id: VisitId,
    stream: Camera,
    index: Index,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
    fmt: Annotated[Literal["png", "y4m"] | None, Query(alias="format")] = None,
    accept: Annotated[str | None, Header()] = None,
) -> Response:
    """One decoded frame: the RGB PNG, or (``Accept: video/x-yuv4mpeg`` or ``?format=y4m``)
    a one-frame 4:2:0 y4m holding the decoded planes exactly. ``X-Roi-Exact`` tells whether
    the frame has an exact ROI, ``X-Captured-At`` when it was captured."""
    kind = fmt or ("y4m" if accept and Y4M_MEDIA_TYPE in accept.lower() else "png")
    visit, flagged, reason, frame = await _decoded(
        request, db, principal, audit, visit_id, stream, index, "frame"
    )
    if kind == "y4m":
        body = frames.to_y4m(frame.planes, await _stream_rate(db, visit.id, stream))
        media_type = Y4M_MEDIA_TYPE
    else:
        body = frames.to_png(frame.planes)
        media_type = "image/png"
    await _record(audit, visit, flagged, reason, view="frame", stream=stream, index=index,
                  format=kind)  # fmt: skip
    return Response(body, media_type=media_type, headers=_frame_headers(frame, index))


@router.get(
    "/visits/{visit_id}/streams/{stream}/frames",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}, Y4M_MEDIA_TYPE: {}}, "description": "the frame"},
        **problem_responses(409, 500),
    },
)
async def read_frame_at(
    request: Request,
    visit_id: VisitId,
    stream: Camera,
    at: Annotated[datetime, Query(description="a time (ISO 8601, with its zone)")],
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
    fmt: Annotated[Literal["png", "y4m"] | None, Query(alias="format")] = None,
    accept: Annotated[str | None, Header()] = None,
) -> Response:
    """The frame shown at time ``at``: the latest captured at or before it (server clock),
    answered as ``GET .../frames/{index}`` (``X-Frame-Index`` names it); 404 before the
    stream's first frame."""
    visit, _, _ = await _visible(db, principal, audit, visit_id)
    moment = at if at.tzinfo else at.replace(tzinfo=UTC)
    index = await db.scalar(
        select(MediaFrame.frame_index)
        .where(
            MediaFrame.encounter_id == visit.id,
            MediaFrame.stream == stream,
            MediaFrame.captured_at <= moment.astimezone(UTC),
        )
        .order_by(MediaFrame.captured_at.desc(), MediaFrame.frame_index.desc())
        .limit(1)
    )
    if index is None:
        raise NotFoundError(f"the visit holds no frame of {stream} at or before {iso(moment)}")
    return await read_frame(request, visit_id, stream, int(index), db, principal, audit,
                            fmt, accept)  # fmt: skip


@router.get(
    "/visits/{visit_id}/streams/{stream}/frames/{index}/roi.png",
    response_class=Response,
    responses={
        200: {"content": {"image/png": {}}, "description": "the mask"},
        **problem_responses(409, 500),
    },
)
async def read_roi_mask(
    request: Request,
    visit_id: VisitId,
    stream: Camera,
    index: Index,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
) -> Response:
    """The frame's exact-ROI mask: an 8-bit PNG, 255 where the samples are exact, 0
    elsewhere (all 0 for a frame coded lossy only)."""
    visit, flagged, reason, frame = await _decoded(
        request, db, principal, audit, visit_id, stream, index, "roi"
    )
    body = frames.mask_png(frame.mask)
    await _record(audit, visit, flagged, reason, view="roi", stream=stream, index=index)
    return Response(body, media_type="image/png", headers=_frame_headers(frame, index))


@router.get(
    "/visits/{visit_id}/streams/{stream}/units/{index}",
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "the unit"},
        **problem_responses(500),
    },
)
async def read_unit(
    request: Request,
    visit_id: VisitId,
    stream: AnyStream,
    index: Index,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
) -> Response:
    """The access unit exactly as the robot's encoder produced it (its SHA-256 is the
    manifest's), for clients that decode themselves."""
    ctx = _ctx(request)
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    try:
        row, unit = await frames.load_unit(db, ctx.store, ctx.keys.kek, visit.id, stream, index)
    except IntegrityError as exc:
        raise await _integrity_failure(
            audit, visit, exc, view="unit", stream=stream, index=index
        ) from exc
    await _record(audit, visit, flagged, reason, view="unit", stream=stream, index=index)
    return Response(
        unit,
        media_type="application/octet-stream",
        headers={
            "X-Captured-At": iso(row.captured_at),
            "X-Key-Frame": "true" if row.is_keyframe else "false",
            "X-Sha256": row.sha256,
            "Cache-Control": "no-store",
        },
    )


# --- requests to the robot -----------------------------------------------------------------


class RobotRequest(BaseModel):
    """What a physician asks of the robot during a live visit."""

    model_config = ConfigDict(extra="forbid")

    what: Literal["key_frame", "roi", "sensors"]
    stream: Literal["camera-1", "camera-2", "camera-3", "camera-4"] | None = None
    polygon: (
        Annotated[
            list[
                tuple[
                    Annotated[float, Field(ge=0, le=8192)], Annotated[float, Field(ge=0, le=8192)]
                ]
            ],
            Field(min_length=3, max_length=256),
        ]
        | None
    ) = None


@router.post("/visits/{visit_id}/requests", status_code=202)
async def request_robot(
    visit_id: VisitId,
    body: RobotRequest,
    request: Request,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
) -> dict[str, Any]:
    """Ask the visit's robot for a key frame, an ROI redraw (``polygon`` in pixels of the
    stream's camera) or a sensor upload; 409 when the robot is not connected for the visit."""
    if principal.role != Role.physician:
        raise AccessDenied("requests to the robot are the physician's")
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    if body.what == "roi" and body.polygon is None:
        raise RuleViolation("an ROI redraw needs a polygon", field="polygon")
    push = msg.Request(visit_id=str(visit.id), what=body.what, stream=body.stream,
                       polygon=body.polygon, by=str(principal.id))  # fmt: skip
    delivered = await _ctx(request).ingest.push(visit.id, push)
    await audit.record(
        AuditAction.execute, ENTITY, visit.id, patient_id=visit.patient_id, break_glass=flagged,
        reason=reason, detail={"request": body.what, "stream": body.stream,
                               "delivered": delivered},
    )  # fmt: skip
    await audit.commit()
    if not delivered:
        raise ConflictError("the visit's robot is not connected now")
    return {"delivered": True}
