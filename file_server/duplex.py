"""The duplex: the physician's camera and microphone forwarded to the visit's robot.

Two WebSockets over TLS meet here, per visit (:mod:`shared.protocol.duplex` for the
messages):

- ``/visits/{visit_id}/duplex``: the physician's client sends its units (H.264 pictures and
  Opus packets it coded from the browser's camera and microphone). Admission is the live
  views' (:mod:`file_server.api.live`): a physician who may see the visit (its physician,
  the patient's care team, a live break-glass grant), the visit in progress; refusals are
  the live routes' (close 1008 with the reason, audited ``denied``; 4401 for a deactivated
  account; a visit not in progress gets ``end`` ``not-live`` and 1000). One call per visit:
  a second physician is refused with :data:`CLOSE_BUSY`. An admitted call is audited once
  (``create`` of ``Media``, ``detail.channel = "duplex"``), and every ``live_recheck_s``
  the account, the sign-in, the access and the visit's status are checked again (a
  physician who lost them is cut off: 1008, audited).
- ``/ingest/visits/{visit_id}/duplex``: the robot (its bearer token, the robot the visit
  is being ingested from) opens it when its control channel tells it ``request`` /
  ``duplex`` (the server cannot dial a robot behind the hospital's NAT); only while a call
  waits for it.

Why units over these WebSockets and not SRTP to the robot, as the issue first said: the
robot dials out (to the control channel and to the media ports it is told), so the server
has no UDP path *to* the robot without ICE/STUN-style hole punching on the robot's side,
and the robot's media sessions are send-only (RTP out, RTCP back). The TLS WebSocket the
robot opens gives the same confidentiality and integrity (TLS 1.2+ with the hospital's CA,
as the control channel), crosses the NAT the same way, and needs no new keying. TCP's
head-of-line blocking costs latency on a lossy link; the physician's client bounds what it
queues (video drops to the next key picture, :mod:`physician_client.duplex`), and the
server forwards each message as it comes with the robot's TCP flow control pushing back.

Nothing is stored here and nothing re-encoded: the messages pass through in memory. Logs
carry the visit id and counts only.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import uuid
from dataclasses import dataclass, field
from typing import Any

from fastapi import APIRouter, FastAPI, WebSocket
from starlette.websockets import WebSocketDisconnect

from file_server.api.live import (
    ENTITY,
    Refused,
    _admission,
    _patient_of,
    _principal,
    _refuse,
    _withdrawn,
)
from file_server.context import ServerContext
from shared.api.access import audit_denial
from shared.api.authn import WS_CLOSE_UNAUTHORIZED
from shared.api.deps import AuditRecorder, Principal
from shared.db import Encounter, EncounterStatus
from shared.db.audit import AuditAction, AuditOutcome
from shared.protocol import control as msg
from shared.protocol import duplex, live
from shared.security.tokens import Claims

log = logging.getLogger(__name__)
router = APIRouter(tags=["duplex"])

#: Another physician is already talking to this bedside (4000 + HTTP 409).
CLOSE_BUSY = 4409
#: How long a call waits for the robot to open its end, seconds.
ROBOT_JOIN_S = 20.0
#: The audit entries' detail.
DETAIL = {"channel": "duplex"}


@dataclass
class Call:
    """One physician talking to one visit's robot."""

    visit_id: uuid.UUID
    physician_id: uuid.UUID
    physician_ws: WebSocket
    robot_ws: WebSocket | None = None
    joined: asyncio.Event = field(default_factory=asyncio.Event)
    ended: asyncio.Event = field(default_factory=asyncio.Event)
    reason: str | None = None
    counts: dict[str, int] = field(
        default_factory=lambda: {
            "video": 0,
            "audio": 0,
            "bytes": 0,
            "key_requests": 0,
            "refused": 0,
        }  # fmt: skip
    )
    physician_lock: asyncio.Lock = field(default_factory=asyncio.Lock)

    def end(self, reason: str) -> None:
        if self.reason is None:
            self.reason = reason
        self.ended.set()


def calls_of(app: FastAPI) -> dict[uuid.UUID, Call]:
    """The open calls of this server (kept on the app's state)."""
    found: dict[uuid.UUID, Call] | None = getattr(app.state, "duplex_calls", None)
    if found is None:
        found = {}
        app.state.duplex_calls = found
    return found


async def _end_socket(ws: WebSocket, reason: str, code: int = live.CLOSE_NORMAL) -> None:
    with contextlib.suppress(Exception):
        await ws.send_text(live.text("end", reason=reason))
    with contextlib.suppress(Exception):
        await ws.close(code=code, reason=reason[:120])


@router.websocket("/visits/{visit_id}/duplex")
async def physician_duplex(ws: WebSocket, visit_id: str) -> None:
    """The physician's end of a call (see the module)."""
    ctx: ServerContext = ws.app.state.ctx
    state: dict[str, Any] = ws.scope.get("state", {})
    claims: Claims | None = state.get("claims")
    try:
        vid = uuid.UUID(visit_id)
    except ValueError:
        await _refuse(ws, live.CLOSE_INVALID, "not a visit id")
        return
    calls = calls_of(ws.app)
    async with ctx.sessions() as db:
        principal = await _principal(db, claims)
        audit = AuditRecorder(db=db, ctx=ctx, principal=principal,
                              request_id=state.get("request_id"),
                              source_ip=ws.client.host if ws.client else None)  # fmt: skip
        if principal is None:
            await _refuse(ws, WS_CLOSE_UNAUTHORIZED, "the account is deactivated")
            return
        try:
            admission = await _admission(db, principal, vid)
        except Refused as exc:
            patient = await _patient_of(db, vid)
            if patient is not None:
                await audit_denial(db, audit, AuditAction.create, ENTITY, vid, patient,
                                   detail=dict(DETAIL))  # fmt: skip
            log.info("duplex call of visit %s refused", vid)
            await _refuse(ws, exc.code, exc.reason)
            return
        if not admission.live:
            await ws.accept()
            await _end_socket(ws, "not-live")
            return
        if vid in calls:
            await _refuse(ws, CLOSE_BUSY, "another physician is talking to this bedside")
            return
        await audit.record(
            AuditAction.create, ENTITY, vid, patient_id=admission.patient_id,
            break_glass=admission.break_glass, reason=admission.reason, detail=dict(DETAIL),
        )  # fmt: skip
        await audit.commit()
    await ws.accept()
    call = calls[vid] = Call(vid, principal.id, ws)
    log.info("duplex call of visit %s opened; asking the robot", vid)
    try:
        await _run_call(ws, ctx, call, principal, state.get("session_id"))
    finally:
        calls.pop(vid, None)
        call.end(call.reason or "physician-left")
        log.info(
            "duplex call of visit %s ended (%s): %d video, %d audio units, %d bytes forwarded, "
            "%d key requests, %d refused", vid, call.reason, call.counts["video"],
            call.counts["audio"], call.counts["bytes"], call.counts["key_requests"],
            call.counts["refused"],
        )  # fmt: skip


async def _run_call(
    ws: WebSocket, ctx: ServerContext, call: Call, principal: Principal,
    session_id: uuid.UUID | None,
) -> None:  # fmt: skip
    request = msg.Request(visit_id=str(call.visit_id), what="duplex", by=str(principal.id))
    if not await ctx.ingest.push(call.visit_id, request):
        call.end("robot-not-connected")
        await _end_socket(ws, "robot-not-connected")
        return
    try:
        await asyncio.wait_for(call.joined.wait(), ROBOT_JOIN_S)
    except TimeoutError:
        call.end("robot-not-connected")
        await _end_socket(ws, "robot-not-connected")
        return
    async with call.physician_lock:
        await ws.send_text(live.text("hello", visit_id=str(call.visit_id), stream="duplex"))
    tasks = [
        asyncio.create_task(_forward(ws, call), name="duplex-forward"),
        asyncio.create_task(_guard(ws, ctx, call, principal, session_id), name="duplex-guard"),
        asyncio.create_task(call.ended.wait(), name="duplex-ended"),
    ]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
    call.end("physician-left")
    if call.reason != "physician-left":
        code = live.CLOSE_POLICY if call.reason == "cut-off" else live.CLOSE_NORMAL
        async with call.physician_lock:
            await _end_socket(ws, call.reason or "ended", code)


async def _forward(ws: WebSocket, call: Call) -> None:
    """The physician's messages to the robot, as they come (a bad one is dropped)."""
    while True:
        message = await ws.receive()
        if message["type"] == "websocket.disconnect":
            return
        data = message.get("bytes")
        if data is None:
            continue  # the physician sends no text messages: ignored
        try:
            unit = duplex.parse(data)
        except live.LiveFormatError:
            call.counts["refused"] += 1
            continue
        robot = call.robot_ws
        if robot is None:
            return
        try:
            await robot.send_bytes(data)
        except (WebSocketDisconnect, RuntimeError, ConnectionError):
            call.end("robot-left")
            return
        call.counts[unit.kind] += 1
        call.counts["bytes"] += len(data)


async def _guard(
    ws: WebSocket, ctx: ServerContext, call: Call, principal: Principal,
    session_id: uuid.UUID | None,
) -> None:  # fmt: skip
    """Every ``live_recheck_s``: may the physician still talk to this bedside?"""
    while True:
        await asyncio.sleep(ctx.settings.live_recheck_s)
        async with ctx.sessions() as db:
            why = await _withdrawn(db, principal, session_id, call.visit_id)
            if why is None:
                visit = await db.get(Encounter, call.visit_id)
                if visit is None or visit.status != EncounterStatus.in_progress:
                    call.end("visit-ended")
                    return
                continue
            audit = AuditRecorder(db=db, ctx=ctx, principal=principal, request_id=None,
                                  source_ip=ws.client.host if ws.client else None)  # fmt: skip
            await audit.record(
                AuditAction.create, ENTITY, call.visit_id,
                patient_id=await _patient_of(db, call.visit_id), outcome=AuditOutcome.denied,
                detail={**DETAIL, "cut_off": why},
            )  # fmt: skip
            await audit.commit()
        log.info("duplex call of visit %s cut off (%s)", call.visit_id, why)
        call.end("cut-off")
        return


@router.websocket("/ingest/visits/{visit_id}/duplex")
async def robot_duplex(ws: WebSocket, visit_id: str) -> None:
    """The robot's end of a call: the physician's units arrive here (see the module)."""
    ctx: ServerContext = ws.app.state.ctx
    claims: Claims | None = ws.scope.get("state", {}).get("claims")
    try:
        vid = uuid.UUID(visit_id)
    except ValueError:
        await _refuse(ws, live.CLOSE_INVALID, "not a visit id")
        return
    async with ctx.sessions() as db:
        principal = await _principal(db, claims)
    ingest = ctx.ingest.visits.get(vid)
    if principal is None or principal.kind != "robot":
        await _refuse(ws, live.CLOSE_POLICY, "the duplex's robot end is for robots")
        return
    if ingest is None or ingest.robot_id != principal.id:
        await _refuse(ws, live.CLOSE_POLICY, "this visit is not being ingested from this robot")
        return
    call = calls_of(ws.app).get(vid)
    if call is None or call.robot_ws is not None or call.ended.is_set():
        await _refuse(ws, live.CLOSE_INVALID, "no call waits for this visit")
        return
    await ws.accept()
    await ws.send_text(live.text("hello", visit_id=str(vid), stream="duplex"))
    call.robot_ws = ws
    call.joined.set()
    listen = asyncio.create_task(_robot_listen(ws, call), name="duplex-robot")
    ended = asyncio.create_task(call.ended.wait(), name="duplex-robot-ended")
    try:
        await asyncio.wait({listen, ended}, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for task in (listen, ended):
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
    call.end("robot-left")
    await _end_socket(ws, call.reason or "ended")


async def _robot_listen(ws: WebSocket, call: Call) -> None:
    """The robot's messages: ``key_frame`` goes on to the physician's client."""
    while True:
        message = await ws.receive()
        if message["type"] == "websocket.disconnect":
            return
        raw = message.get("text")
        if raw is None:
            continue
        try:
            body = live.parse_text(raw)
        except live.LiveFormatError:
            continue
        if body["type"] == "key_frame":
            call.counts["key_requests"] += 1
            async with call.physician_lock:  # beside the physician's own task's sends
                with contextlib.suppress(Exception):
                    await call.physician_ws.send_text(live.text("key_frame"))
