"""Reading the audit trail (admins), e.g. to review break-glass accesses."""

from __future__ import annotations

import uuid

from fastapi import APIRouter
from sqlalchemy import select

from admin.api.paging import PageDep, fetch_page
from admin.schemas import AuditEventPublic, Page
from shared.api.deps import AdminDep, AuditDep, DbDep
from shared.api.problems import problem_responses
from shared.db import AuditEvent
from shared.db.audit import AuditAction

router = APIRouter(prefix="/audit", tags=["audit"], responses=problem_responses(400, 401, 403, 422))


@router.get("", response_model=Page[AuditEventPublic])
async def list_audit(
    db: DbDep,
    _: AdminDep,
    page: PageDep,
    audit: AuditDep,
    patient_id: uuid.UUID | None = None,
    actor_id: uuid.UUID | None = None,
    break_glass: bool | None = None,
) -> Page[AuditEventPublic]:
    """Audit entries, newest first."""
    query = select(AuditEvent).order_by(AuditEvent.seq.desc())
    if patient_id is not None:
        query = query.where(AuditEvent.patient_id == patient_id)
    if actor_id is not None:
        query = query.where(AuditEvent.actor_id == actor_id)
    if break_glass is not None:
        query = query.where(AuditEvent.break_glass == break_glass)
    rows, total = await fetch_page(db, query, page)
    items = [AuditEventPublic.model_validate(r) for r in rows]
    await audit.record(
        AuditAction.read, "AuditEvent", None, patient_id=patient_id, detail={"count": len(rows)}
    )
    await audit.commit()  # reading the trail is itself recorded
    return page.wrap(items, total)
