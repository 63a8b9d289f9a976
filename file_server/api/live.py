"""Live views: ``GET /visits/{visit_id}/live/{stream}`` (a WebSocket) for the care team's
physicians.

The bearer token is checked at the door (:class:`shared.api.authn.BearerAuthMiddleware`: no
token, a bad one or an ended sign-in closes the handshake with 4401). Here the account is
loaded (active), and the caller must be a physician who may see the visit as the records
API decides (:func:`shared.api.access.visit_filter`: the visit's physician or the patient's
care team; a live break-glass grant admits, flagged in the audit trail). Any other caller is
refused with close code :data:`~shared.protocol.live.CLOSE_POLICY` (1008) and the reason,
after the handshake (so the client sees the code); a refusal of an existing visit is audited
as ``denied`` with its patient. An admitted subscription is audited once (``read`` of
``Media``, ``detail.view = "live"``), then the relay's messages flow
(:mod:`shared.protocol.live`: binary units, text ``hello`` / ``skipped`` / ``end``) until
the stream ends (close 1000), the viewer leaves, or its access ends: every
``live_recheck_s`` the account, the sign-in and the care-team membership (or the grant) are
checked again, and a viewer who lost them is cut off (1008, audited).

A viewer may send ``{"type": "key_frame"}`` when it lost sync; the relay then asks the robot
for a key unit (rate limited per stream).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import uuid
from dataclasses import dataclass
from typing import Any

from fastapi import APIRouter, WebSocket
from sqlalchemy import select
from sqlalchemy.ext.asyncio import AsyncSession
from starlette.websockets import WebSocketDisconnect, WebSocketState

from file_server.context import ServerContext
from file_server.relay import Relay, Subscription
from shared.api.access import audit_denial, live_break_glass, visit_filter
from shared.api.authn import WS_CLOSE_UNAUTHORIZED
from shared.api.deps import ROBOT_ROLE, AuditRecorder, Principal
from shared.db import Encounter, EncounterStatus, Robot, Role, User
from shared.db.access import sign_in_is_live
from shared.db.audit import AuditAction, AuditOutcome
from shared.protocol import live
from shared.security.tokens import Claims

log = logging.getLogger(__name__)

router = APIRouter(tags=["live"])

#: The audit trail's entity type (as the records API's media reads).
ENTITY = "Media"
#: The streams a viewer may subscribe to.
LIVE_STREAMS = ("camera-1", "camera-2", "camera-3", "camera-4", "audio")
#: The refusal of a visit that does not exist or that the caller may not see (alike).
NOT_VISIBLE = "no such visit among those you may see"


@dataclass(frozen=True)
class Admission:
    """Why a viewer may watch: the visit and whether only a break-glass grant allows it."""

    visit_id: uuid.UUID
    patient_id: uuid.UUID
    live: bool
    break_glass: bool
    reason: str | None


class Refused(Exception):
    """The viewer may not watch (``reason`` goes out as the close reason)."""

    def __init__(self, reason: str, code: int = live.CLOSE_POLICY) -> None:
        super().__init__(reason)
        self.reason = reason
        self.code = code


def _relay(ctx: ServerContext) -> Relay:
    relay = ctx.ingest.relay
    if relay is None:  # pragma: no cover - the app always installs one
        raise RuntimeError("the file server runs without a live relay")
    return relay


async def _principal(db: AsyncSession, claims: Claims | None) -> Principal | None:
    """The caller, if its account (or robot) is still active."""
    if claims is None:
        return None
    if claims.subject_kind == "robot":
        robot = await db.get(Robot, claims.subject_id)
        return None if robot is None or not robot.active else Principal("robot", robot.id,
                                                                         ROBOT_ROLE)  # fmt: skip
    user = await db.get(User, claims.subject_id)
    if user is None or not user.active:
        return None
    return Principal("user", user.id, user.role.value)


async def _admission(db: AsyncSession, principal: Principal, visit_id: uuid.UUID) -> Admission:
    """Whether ``principal`` may watch ``visit_id`` now (no audit entry here).

    Raises
    ------
    Refused
        Not a physician, no such visit, or not one this physician may see.
    """
    visit = await db.get(Encounter, visit_id)
    if visit is None:
        raise Refused(NOT_VISIBLE)
    if principal.role != Role.physician:
        raise Refused("live views are for the patient's physicians")
    allowed = await db.scalar(
        select(Encounter.id).where(Encounter.id == visit_id, visit_filter(principal))
    )
    is_live = visit.status == EncounterStatus.in_progress
    if allowed is not None:
        return Admission(visit.id, visit.patient_id, is_live, False, None)
    grant = await live_break_glass(db, principal.id, visit.patient_id)
    if grant is not None:
        return Admission(visit.id, visit.patient_id, is_live, True, grant.reason)
    raise Refused(NOT_VISIBLE)


async def _patient_of(db: AsyncSession, visit_id: uuid.UUID) -> uuid.UUID | None:
    visit = await db.get(Encounter, visit_id)
    return None if visit is None else visit.patient_id


async def _refuse(ws: WebSocket, code: int, reason: str) -> None:
    """Accept, then close with ``code`` and ``reason`` (a close before the accept would
    reach the client as a bare HTTP 403)."""
    with contextlib.suppress(Exception):
        if ws.client_state == WebSocketState.CONNECTING:
            await ws.accept()
        await ws.close(code=code, reason=reason[:120])


@router.websocket("/visits/{visit_id}/live/{stream}")
async def watch_live(ws: WebSocket, visit_id: str, stream: str) -> None:
    """A physician's live view of one stream of a visit in progress (see the module)."""
    ctx: ServerContext = ws.app.state.ctx
    relay = _relay(ctx)
    scope_state: dict[str, Any] = ws.scope.get("state", {})
    claims: Claims | None = scope_state.get("claims")
    try:
        vid = uuid.UUID(visit_id)
    except ValueError:
        relay.counts["live_refused"] += 1
        await _refuse(ws, live.CLOSE_INVALID, "not a visit id")
        return
    if stream not in LIVE_STREAMS:
        relay.counts["live_refused"] += 1
        await _refuse(
            ws, live.CLOSE_INVALID, f"no stream {stream[:20]!r}: {', '.join(LIVE_STREAMS)}"
        )
        return
    async with ctx.sessions() as db:
        principal = await _principal(db, claims)
        audit = AuditRecorder(
            db=db,
            ctx=ctx,
            principal=principal,
            request_id=scope_state.get("request_id"),
            source_ip=ws.client.host if ws.client else None,
        )
        if principal is None:  # deactivated since the token was issued (as the door: 4401)
            relay.counts["live_refused"] += 1
            await _refuse(ws, WS_CLOSE_UNAUTHORIZED, "the account is deactivated")
            return
        try:
            admission = await _admission(db, principal, vid)
        except Refused as exc:
            relay.counts["live_refused"] += 1
            patient = await _patient_of(db, vid)
            if patient is not None:
                await audit_denial(
                    db, audit, AuditAction.read, ENTITY, vid, patient,
                    detail={"view": "live", "stream": stream},
                )  # fmt: skip
            log.info("live view of visit %s refused", vid)
            await _refuse(ws, exc.code, exc.reason)
            return
        if not admission.live:
            await ws.accept()
            await ws.send_text(live.text("end", reason="not-live"))
            await ws.close(code=live.CLOSE_NORMAL, reason="the visit is not in progress")
            return
        await audit.record(
            AuditAction.read, ENTITY, admission.visit_id, patient_id=admission.patient_id,
            break_glass=admission.break_glass, reason=admission.reason,
            detail={"view": "live", "stream": stream},
        )  # fmt: skip
        await audit.commit()
    assert principal is not None
    await ws.accept()
    sub = relay.subscribe(vid, stream)
    log.info("live view of visit %s %s opened", vid, stream)
    try:
        await ws.send_text(live.text("hello", visit_id=str(vid), stream=stream))
        await _serve(ws, ctx, relay, sub, principal, scope_state.get("session_id"))
    except (WebSocketDisconnect, ConnectionError, RuntimeError):
        pass
    finally:
        relay.unsubscribe(sub)
        log.info(
            "live view of visit %s %s closed (%s): %d units sent, %d dropped, %d skips",
            vid, stream, sub.ended, sub.sent, sub.dropped, sub.skips,
        )  # fmt: skip


async def _serve(
    ws: WebSocket,
    ctx: ServerContext,
    relay: Relay,
    sub: Subscription,
    principal: Principal,
    session_id: uuid.UUID | None,
) -> None:
    """Run the subscription: send what the relay queues, listen to the viewer, recheck
    access; whichever ends first ends the others."""
    tasks = [
        asyncio.create_task(_pump(ws, sub), name="live-pump"),
        asyncio.create_task(_listen(ws, relay, sub), name="live-listen"),
        asyncio.create_task(_guard(ws, ctx, relay, sub, principal, session_id), name="live-guard"),
    ]
    try:
        done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
    for task in done:
        exc = task.exception()
        if exc is not None and not isinstance(
            exc, WebSocketDisconnect | ConnectionError | RuntimeError | OSError
        ):
            log.error("live view task %s failed", task.get_name(), exc_info=exc)


async def _pump(ws: WebSocket, sub: Subscription) -> None:
    while True:
        item = await sub.next()
        if item is None:
            break
        if isinstance(item, bytes):
            await ws.send_bytes(item)
        else:
            await ws.send_text(item)
    reason = sub.ended or "ended"
    code = live.CLOSE_GOING_AWAY if reason == "server-stopping" else live.CLOSE_NORMAL
    if reason not in ("cut-off", "unsubscribed", "viewer-left"):
        await ws.send_text(live.text("end", reason=reason))
        await ws.close(code=code, reason=reason)


async def _listen(ws: WebSocket, relay: Relay, sub: Subscription) -> None:
    """The viewer's messages: ``key_frame`` asks for a key unit; a disconnect ends it."""
    while True:
        message = await ws.receive()
        if message["type"] == "websocket.disconnect":
            sub.end(sub.ended or "viewer-left")
            return
        raw = message.get("text")
        if raw is None:
            continue  # viewers send no binary messages: ignored
        try:
            body = live.parse_text(raw)
        except live.LiveFormatError:
            continue
        if body["type"] == "key_frame":
            relay.request_key(sub.visit_id, sub.stream)


async def _guard(
    ws: WebSocket,
    ctx: ServerContext,
    relay: Relay,
    sub: Subscription,
    principal: Principal,
    session_id: uuid.UUID | None,
) -> None:
    """Every ``live_recheck_s``: is the account active, the sign-in live, the visit still
    one this physician may see? If not, cut the viewer off (audited)."""
    while True:
        await asyncio.sleep(ctx.settings.live_recheck_s)
        async with ctx.sessions() as db:
            why = await _withdrawn(db, principal, session_id, sub.visit_id)
            if why is None:
                continue
            relay.counts["live_cut_off"] += 1
            audit = AuditRecorder(db=db, ctx=ctx, principal=principal, request_id=None,
                                  source_ip=ws.client.host if ws.client else None)  # fmt: skip
            patient = await _patient_of(db, sub.visit_id)
            await audit.record(
                AuditAction.read, ENTITY, sub.visit_id, patient_id=patient,
                outcome=AuditOutcome.denied,
                detail={"view": "live", "stream": sub.stream, "cut_off": why},
            )  # fmt: skip
            await audit.commit()
        log.info("live view of visit %s %s cut off (%s)", sub.visit_id, sub.stream, why)
        sub.end("cut-off")
        await ws.close(code=live.CLOSE_POLICY, reason="access to this visit has ended")
        return


async def _withdrawn(
    db: AsyncSession, principal: Principal, session_id: uuid.UUID | None, visit_id: uuid.UUID
) -> str | None:
    """Why the viewer may watch no more (``None``: it still may)."""
    user = await db.get(User, principal.id)
    if user is None or not user.active:
        return "account"
    if session_id is not None and not await sign_in_is_live(db, session_id, principal.id):
        return "sign-in"
    try:
        await _admission(db, principal, visit_id)
    except Refused:
        return "access"
    return None
