"""The append-only audit trail (FHIR AuditEvent) and its database shell.

Every change of patient data appends one :class:`AuditEvent` in the same transaction as the
change, so a change is never recorded without happening or the reverse; every read appends
its entry through :class:`AuditWriter` before the data is returned.
Appends are serialised (PostgreSQL: a transaction-scoped advisory lock; SQLite: every
transaction is ``BEGIN IMMEDIATE``) so the chain of MACs (:mod:`shared.security.auditchain`)
never forks. Database triggers refuse UPDATE and DELETE on the table; in production the
services connect as a role that may not touch the triggers either
(:func:`service_role_grants`).

After every commit that appended entries the new head goes to the head log outside the
database, with a signed checkpoint now and then (:mod:`shared.security.checkpoint`), so a
truncated or rewritten chain is found by ``telemed admin audit verify``.
"""

from __future__ import annotations

import asyncio
import enum
import hashlib
import hmac
import logging
import os
import re
import uuid
from collections.abc import AsyncIterator, Sequence
from datetime import datetime
from typing import Any

from sqlalchemy import JSON, String, Text, event, insert, select, text
from sqlalchemy.ext.asyncio import AsyncSession, async_sessionmaker
from sqlalchemy.orm import Mapped, Session, SessionTransaction, mapped_column

from shared.db.base import Base, enum_type, utcnow
from shared.security.auditchain import (
    CHAINED_FIELDS,
    GENESIS_MAC,
    Anchor,
    ChainReport,
    chain_mac,
    verify_chain,
)
from shared.security.checkpoint import (
    ENV_CHECKPOINT_KEY,
    ENV_HEAD_LOG,
    ENV_INTERVAL,
    HeadAnchor,
    anchor_config,
)

logger = logging.getLogger(__name__)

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
    __table_args__ = {"info": {"append_only": True}}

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


#: Names typed at sign-in that an entry's ``detail`` may carry: kept only when they name an
#: account or robot (:func:`typed_identifier_digest` otherwise).
TYPED_IDENTIFIERS = ("username", "client_id")


def typed_identifier_digest(key: bytes, name: str, value: str) -> str:
    """A keyed digest of typed text that names no account, stored instead of the text.

    A password typed into the username field must not land in the trail, yet repeated tries
    of one typed name stay recognisable. The HMAC key is the audit key (domain-separated),
    so the digest cannot be tested against guesses without it.

    Parameters
    ----------
    key : bytes
        The audit MAC key.
    name : str
        The field (``username``, ``client_id``).
    value : str
        The text as typed.

    Returns
    -------
    str
        32 hex digits.
    """
    message = b"telemed-audit-typed-identifier\x00" + name.encode() + b"\x00" + value.encode()
    return hmac.new(key, message, hashlib.sha256).hexdigest()[:32]


def _entry_values(fields: dict[str, Any]) -> dict[str, Any]:
    unknown = set(fields) - set(CHAINED_FIELDS)
    if unknown:
        raise TypeError(f"unknown audit fields: {sorted(unknown)}")
    values: dict[str, Any] = dict.fromkeys(CHAINED_FIELDS)
    values["break_glass"] = False
    values.update(fields)
    values["action"] = AuditAction(values["action"])
    values["outcome"] = AuditOutcome(values["outcome"] or AuditOutcome.success)
    return values


async def append_audit_batch(
    session: AsyncSession, key: bytes, entries: Sequence[dict[str, Any]]
) -> list[int]:
    """Append entries, in order, inside the caller's transaction; return their ``seq``.

    Parameters
    ----------
    session : AsyncSession
        The unit of work; the entries commit or roll back with it.
    key : bytes
        The audit MAC key (32 bytes).
    entries : sequence of dict
        Each holds :data:`~shared.security.auditchain.CHAINED_FIELDS` except ``seq`` and
        ``recorded_at``; omitted ones are null (``break_glass`` false).
    """
    prepared = [_entry_values(dict(e)) for e in entries]
    if not prepared:
        return []
    if session.get_bind().dialect.name == "postgresql":
        await session.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": AUDIT_LOCK_KEY})
    head = (
        await session.execute(
            select(AuditEvent.seq, AuditEvent.mac).order_by(AuditEvent.seq.desc()).limit(1)
        )
    ).first()
    seq, prev = (head[0], head[1]) if head else (0, GENESIS_MAC)
    now = utcnow()
    rows = []
    for values in prepared:
        seq += 1
        values.update(seq=seq, recorded_at=now)
        mac = chain_mac(key, prev, values)
        rows.append({**values, "prev_mac": prev, "mac": mac})
        prev = mac
    await session.execute(insert(AuditEvent), rows)
    session.sync_session.info[_STAGED_HEAD] = (seq, prev)  # anchored once committed
    return [r["seq"] for r in rows]


async def append_audit(session: AsyncSession, key: bytes, **fields: Any) -> int:
    """Append one entry inside the caller's transaction; return its ``seq``."""
    return (await append_audit_batch(session, key, [fields]))[0]


# --- the head, anchored after each commit ---------------------------------------------------

#: ``Session.info`` key of the head a transaction appended (written out once it commits).
_STAGED_HEAD = "telemed_audit_head"
_anchors: dict[tuple[str, ...], HeadAnchor] = {}


def head_anchor(database_url: str) -> HeadAnchor:
    """The head log writer of this process for ``database_url`` (settings from the
    environment: :func:`shared.security.checkpoint.anchor_config`)."""
    env_key = tuple(
        os.environ.get(name, "\0")
        for name in (ENV_HEAD_LOG, ENV_CHECKPOINT_KEY, ENV_INTERVAL, "TELEMED_WORKDIR")
    )
    cache_key = (database_url, *env_key)
    anchor = _anchors.get(cache_key)
    if anchor is None:
        anchor = _anchors[cache_key] = HeadAnchor(anchor_config(database_url))
    return anchor


@event.listens_for(Session, "after_commit")
def _anchor_committed_head(session: Session) -> None:
    staged = session.info.pop(_STAGED_HEAD, None)
    if staged is None:
        return
    url = session.get_bind().engine.url
    head_anchor(url.render_as_string(hide_password=True)).record(*staged)


@event.listens_for(Session, "after_transaction_end")
def _forget_uncommitted_head(session: Session, transaction: SessionTransaction) -> None:
    if transaction.parent is None:  # the outermost transaction: committed heads are gone
        session.info.pop(_STAGED_HEAD, None)


class AuditWriter:
    """Group commit of audit entries that need not share the audited transaction.

    A read changes nothing, so its entry need not commit *with* it, only before the data
    leaves the server: the request awaits :meth:`append`, which returns once the entry is
    durable. Entries queued while a batch is being written go into the next batch, so
    concurrent readers share one lock, one head lookup and one commit. Changes keep
    appending inside their own transaction (:func:`append_audit`).
    """

    def __init__(self, sessions: async_sessionmaker[AsyncSession], key: bytes) -> None:
        self._sessions = sessions
        self._key = key
        self._pending: list[tuple[dict[str, Any], asyncio.Future[None]]] = []
        self._drainer: asyncio.Task[None] | None = None

    async def append(self, entries: Sequence[dict[str, Any]]) -> None:
        """Queue ``entries`` and wait until they are committed; raise if that fails."""
        if not entries:
            return
        loop = asyncio.get_running_loop()
        futures = []
        for entry in entries:
            fut: asyncio.Future[None] = loop.create_future()
            self._pending.append((dict(entry), fut))
            futures.append(fut)
        if self._drainer is None or self._drainer.done():
            self._drainer = asyncio.create_task(self._drain())
        await asyncio.gather(*(asyncio.shield(f) for f in futures))

    async def _drain(self) -> None:
        while self._pending:
            batch, self._pending = self._pending, []
            try:
                async with self._sessions() as db:
                    await append_audit_batch(db, self._key, [entry for entry, _ in batch])
                    await db.commit()
            except Exception as exc:  # each waiting request fails; nothing is half-written
                logger.error("audit batch of %d entries failed", len(batch), exc_info=exc)
                for _, fut in batch:
                    if not fut.done():
                        fut.set_exception(exc)
            else:
                for _, fut in batch:
                    if not fut.done():
                        fut.set_result(None)

    async def close(self) -> None:
        """Wait for queued entries (service shutdown)."""
        if self._drainer is not None:
            await asyncio.gather(self._drainer, return_exceptions=True)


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


async def verify_audit(
    session: AsyncSession, key: bytes, anchors: Sequence[Anchor] = ()
) -> ChainReport:
    """Verify the whole stored chain (streamed in batches), and against ``anchors`` (heads
    kept outside the database: read them *before* calling, so none is newer than the
    chain read here)."""
    rows = [row async for row in _rows(session)]
    return verify_chain(key, rows, anchors)


_ROLE_NAME = re.compile(r"^[a-z_][a-z0-9_]{0,62}$")


def service_role_grants(role: str, schema: str = "public") -> list[str]:
    """The SQL giving the services' PostgreSQL role what they need, and nothing more.

    Migrations run as the tables' owner; the services connect as ``role``, which may read
    and write the records but not the schema (no DDL: it owns nothing, so it can neither
    disable, drop nor replace a trigger, and ``session_replication_role`` is a superuser's),
    and only read and append the append-only tables (``info["append_only"]``:
    ``audit_event``, the visit comment history). Run it as the owner after every
    ``alembic upgrade`` (new tables need their grants).

    Parameters
    ----------
    role : str
        An existing login role, neither superuser nor owner (lower case, ``[a-z0-9_]``).
    schema : str, optional
        The schema holding the tables.

    Returns
    -------
    list of str
        Statements to run in order.
    """
    for name in (role, schema):
        if not _ROLE_NAME.match(name):
            raise ValueError(f"not a plain lower-case SQL name: {name!r}")
    r, sc = f'"{role}"', f'"{schema}"'
    statements = [
        f"REVOKE CREATE ON SCHEMA {sc} FROM PUBLIC",
        f"REVOKE ALL ON ALL TABLES IN SCHEMA {sc} FROM {r}",
        f"GRANT USAGE ON SCHEMA {sc} TO {r}",
    ]
    for table in sorted(Base.metadata.tables.values(), key=lambda t: t.name):
        rights = (
            "SELECT, INSERT" if table.info.get("append_only") else "SELECT, INSERT, UPDATE, DELETE"
        )
        statements.append(f'GRANT {rights} ON TABLE {sc}."{table.name}" TO {r}')
    statements += [
        f'GRANT SELECT ON TABLE {sc}."alembic_version" TO {r}',
        f"GRANT USAGE, SELECT ON ALL SEQUENCES IN SCHEMA {sc} TO {r}",
    ]
    return statements
