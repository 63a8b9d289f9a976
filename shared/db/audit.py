"""The append-only audit trail (FHIR AuditEvent) and its database shell.

Every read or change of patient data appends one :class:`AuditEvent` in the same transaction
as the work it records, so an access is never recorded without happening or the reverse.
Appends are serialised (PostgreSQL: a transaction-scoped advisory lock; SQLite: every
transaction is ``BEGIN IMMEDIATE``) so the chain of MACs (:mod:`shared.security.auditchain`)
never forks. Database triggers refuse UPDATE and DELETE on the table.
"""

from __future__ import annotations

import enum
import uuid
from collections.abc import AsyncIterator
from datetime import datetime
from typing import Any

from sqlalchemy import JSON, String, Text, select, text
from sqlalchemy.ext.asyncio import AsyncSession
from sqlalchemy.orm import Mapped, mapped_column

from shared.db.base import Base, enum_type, utcnow
from shared.security.auditchain import (
    CHAINED_FIELDS,
    GENESIS_MAC,
    ChainReport,
    chain_mac,
    verify_chain,
)

#: Arbitrary constant naming the audit append lock on PostgreSQL.
AUDIT_LOCK_KEY = 0x7E1E_A0D1


class AuditAction(enum.StrEnum):
    """FHIR ``AuditEventAction``: Create, Read, Update, Delete, Execute."""

    create = "C"
    read = "R"
    update = "U"
    delete = "D"
    execute = "E"


class AuditOutcome(enum.StrEnum):
    success = "success"
    denied = "denied"
    failure = "failure"


class AuditEvent(Base):
    """One audited access. Never updated, never deleted."""

    __tablename__ = "audit_event"

    seq: Mapped[int] = mapped_column(primary_key=True, autoincrement=False)
    recorded_at: Mapped[datetime]
    actor_kind: Mapped[str] = mapped_column(String(16), comment="user, robot or system")
    actor_id: Mapped[uuid.UUID | None]
    actor_role: Mapped[str | None] = mapped_column(String(16))
    action: Mapped[AuditAction] = mapped_column(enum_type(AuditAction))
    entity_type: Mapped[str] = mapped_column(String(32))
    entity_id: Mapped[str | None] = mapped_column(String(64))
    patient_id: Mapped[uuid.UUID | None] = mapped_column(index=True)
    outcome: Mapped[AuditOutcome] = mapped_column(enum_type(AuditOutcome))
    break_glass: Mapped[bool] = mapped_column(default=False)
    reason: Mapped[str | None] = mapped_column(Text)
    request_id: Mapped[str | None] = mapped_column(String(64))
    source_ip: Mapped[str | None] = mapped_column(String(64))
    detail: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    prev_mac: Mapped[str] = mapped_column(String(64))
    mac: Mapped[str] = mapped_column(String(64))


async def append_audit(session: AsyncSession, key: bytes, **fields: Any) -> AuditEvent:
    """Append one entry inside the caller's transaction and return it.

    Parameters
    ----------
    session : AsyncSession
        The unit of work being audited; the entry commits or rolls back with it.
    key : bytes
        The audit MAC key (32 bytes).
    **fields
        The :data:`~shared.security.auditchain.CHAINED_FIELDS` except ``seq`` and
        ``recorded_at``; omitted ones are null (``break_glass`` false).
    """
    unknown = set(fields) - set(CHAINED_FIELDS)
    if unknown:
        raise TypeError(f"unknown audit fields: {sorted(unknown)}")
    bind = session.get_bind()
    if bind.dialect.name == "postgresql":
        await session.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": AUDIT_LOCK_KEY})
    head = (
        await session.execute(
            select(AuditEvent.seq, AuditEvent.mac).order_by(AuditEvent.seq.desc()).limit(1)
        )
    ).first()
    seq, prev = (head[0] + 1, head[1]) if head else (1, GENESIS_MAC)
    values: dict[str, Any] = dict.fromkeys(CHAINED_FIELDS)
    values["break_glass"] = False
    values.update(fields)
    values.update(seq=seq, recorded_at=utcnow())
    values["action"] = AuditAction(values["action"])
    values["outcome"] = AuditOutcome(values["outcome"] or AuditOutcome.success)
    event = AuditEvent(**values, prev_mac=prev, mac=chain_mac(key, prev, values))
    session.add(event)
    await session.flush()
    return event


async def _rows(session: AsyncSession, batch: int = 5000) -> AsyncIterator[dict[str, Any]]:
    last = 0
    while True:
        chunk = (
            (
                await session.execute(
                    select(AuditEvent)
                    .where(AuditEvent.seq > last)
                    .order_by(AuditEvent.seq)
                    .limit(batch)
                )
            )
            .scalars()
            .all()
        )
        if not chunk:
            return
        for ev in chunk:
            row = {name: getattr(ev, name) for name in CHAINED_FIELDS}
            row.update(prev_mac=ev.prev_mac, mac=ev.mac)
            yield row
        last = chunk[-1].seq
        session.expunge_all()


async def verify_audit(session: AsyncSession, key: bytes) -> ChainReport:
    """Verify the whole stored chain (streamed in batches)."""
    rows = [row async for row in _rows(session)]
    return verify_chain(key, rows)
