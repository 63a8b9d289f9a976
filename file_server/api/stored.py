"""Store and forward: ``GET /stored-visits``, the visits stored completely, as a long poll.

A physician (or nurse) who was not watching live asks which of the visits they may see are
now held whole by the server (:mod:`file_server.completion`), after a cursor::

    GET /stored-visits?after=CURSOR&wait=25
    {"visits": [{"visit", "patient_id", "practitioner_id", "period_start", "stored_at",
                 "frames"}...], "cursor": "..."}

Visits come in the order they were stored; ``cursor`` (opaque: the last one's ``stored_at``
and id) goes into the next request's ``after``. With nothing new, the answer waits up to
``wait`` seconds (0: answer at once) for a visit to complete, so a client that asks again at
once receives each notice as it happens without holding a database connection while it
waits. Visibility is :func:`shared.api.access.visit_filter`'s (the care team, the escorting
nurse; break-glass grants are for one visit, not for this listing); each visit reported is
audited as a read of the visit with its patient's id. Only ids and times leave: no PHI.
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime
from typing import Annotated, Any

from fastapi import APIRouter, Query, Request
from pydantic import BaseModel
from sqlalchemy import and_, or_, select

from file_server.context import ServerContext
from file_server.manifest import iso
from shared.api.access import visit_filter
from shared.api.deps import AuditDep, ClinicianDep, DbDep, Principal
from shared.api.problems import problem_responses
from shared.db import Encounter
from shared.db.audit import AuditAction
from shared.errors import InputError

router = APIRouter(tags=["records"], responses=problem_responses(401, 403, 422))

#: The longest a poll waits for a visit to complete, seconds (below clients' usual 60 s timeout).
MAX_WAIT_S = 50.0
#: Visits in one answer at most (the cursor pages on).
PAGE = 100


class StoredVisit(BaseModel):
    visit: uuid.UUID
    patient_id: uuid.UUID
    practitioner_id: uuid.UUID
    period_start: str
    stored_at: str
    frames: dict[str, int]


class StoredVisits(BaseModel):
    visits: list[StoredVisit]
    cursor: str | None


def encode_cursor(stored_at: datetime, visit_id: uuid.UUID) -> str:
    """The opaque cursor after a visit: ``ISO-8601 UTC/UUID``."""
    return f"{iso(stored_at.astimezone(UTC))}/{visit_id}"


def decode_cursor(cursor: str) -> tuple[datetime, uuid.UUID]:
    """``(stored_at, visit id)`` of a cursor; :class:`InputError` for anything else."""
    moment, _, visit = cursor.partition("/")
    try:
        at = datetime.fromisoformat(moment.replace("Z", "+00:00"))
        visit_id = uuid.UUID(visit)
    except ValueError:
        raise InputError("after: not a cursor this service gave (ISO-8601 time/UUID)") from None
    if at.tzinfo is None:
        raise InputError("after: the cursor's time has no time zone")
    return at.astimezone(UTC), visit_id


async def _after(
    db: DbDep, principal: Principal, after: tuple[datetime, uuid.UUID] | None
) -> list[Encounter]:
    query = select(Encounter).where(Encounter.stored_at.is_not(None), visit_filter(principal))
    if after is not None:
        at, visit_id = after
        query = query.where(
            or_(Encounter.stored_at > at, and_(Encounter.stored_at == at, Encounter.id > visit_id))
        )
    query = query.order_by(Encounter.stored_at, Encounter.id).limit(PAGE)
    return list((await db.scalars(query)).all())


@router.get("/stored-visits", response_model=StoredVisits)
async def stored_visits(
    request: Request,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
    after: Annotated[
        str | None, Query(max_length=100, description="the cursor of the previous answer")
    ] = None,
    wait: Annotated[
        float, Query(ge=0, le=MAX_WAIT_S, description="seconds to wait when nothing is new")
    ] = 0.0,
) -> StoredVisits:
    """The visits the caller may see that were stored completely after ``after``, oldest
    first; waits up to ``wait`` seconds for one when there is none yet."""
    ctx: ServerContext = request.app.state.ctx
    cursor = decode_cursor(after) if after is not None else None
    visits = await _after(db, principal, cursor)
    if not visits and wait > 0:
        await db.rollback()  # no connection held while waiting
        await ctx.completion.wait(wait)
        visits = await _after(db, principal, cursor)
    out: list[StoredVisit] = []
    for v in visits:
        assert v.stored_at is not None  # the query's
        frames: dict[str, Any] = v.frames_expected or {}
        out.append(
            StoredVisit(
                visit=v.id,
                patient_id=v.patient_id,
                practitioner_id=v.practitioner_id,
                period_start=iso(v.period_start),
                stored_at=iso(v.stored_at),
                frames={str(s): int(n) for s, n in frames.items()},
            )
        )
        await audit.record(
            AuditAction.read, "Encounter", v.id, patient_id=v.patient_id,
            detail={"view": "stored-visits"},
        )  # fmt: skip
    await audit.commit()
    last = visits[-1] if visits else None
    next_cursor = (
        encode_cursor(last.stored_at, last.id)
        if last is not None and last.stored_at is not None
        else after
    )
    return StoredVisits(visits=out, cursor=next_cursor)
