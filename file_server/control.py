"""The file server's end of the control channel: one WebSocket per connected robot.

The bearer token was verified at the door (:class:`shared.api.authn.BearerAuthMiddleware`);
here the robot is loaded (enrolled and active), then each message is parsed
(:mod:`shared.protocol.control`), checked against the replay guard and handled. A bad message
gets an error reply and a log line without PHI; it never ends the server, and after five bad
messages in a row the connection is closed.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import uuid
from datetime import timedelta
from typing import Any

from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from sqlalchemy import select

from file_server import bedside
from file_server.context import ServerContext
from file_server.ingest import IngestRefused, VisitState
from file_server.measurements import store_measurement
from file_server.recorder import utc
from shared.db import Appointment, AppointmentStatus, Encounter, EncounterStatus, Robot
from shared.db.audit import AuditAction, AuditOutcome, append_audit
from shared.protocol import control as msg
from shared.security.envelope import SealError, unseal
from shared.security.tokens import Claims

log = logging.getLogger(__name__)
router = APIRouter()

#: A booking may be opened from this long before its start until this long after its end.
EARLY = timedelta(minutes=30)
LATE = timedelta(hours=2)
CLOCK_PROBE_S = 5.0


def device_key_context(robot_id: uuid.UUID) -> bytes:
    """The associated data the admin service sealed the robot's device key under."""
    return b"robot-device-key:" + str(robot_id).encode()


class Connection:
    """One robot's control connection."""

    def __init__(self, ctx: ServerContext, ws: WebSocket, robot: Robot, device_key: bytes) -> None:
        self.ctx = ctx
        self.ws = ws
        self.robot = robot
        self.device_key = device_key
        self.ids = msg.RequestIds()
        self.clock = msg.ClockEstimate()
        self.visits: dict[uuid.UUID, VisitState] = {}
        self.source_ip = ws.client.host if ws.client else None
        self._send_lock = asyncio.Lock()
        self.closed = False

    async def send(self, message: msg._Message) -> None:
        if self.closed:
            raise ConnectionError("control connection closed")
        async with self._send_lock:
            await self.ws.send_text(msg.encode(message))

    async def audit(
        self,
        action: AuditAction,
        entity: str,
        entity_id: Any = None,
        *,
        patient_id: uuid.UUID | None = None,
        outcome: AuditOutcome = AuditOutcome.success,
        detail: dict[str, Any] | None = None,
    ) -> None:
        await self.ctx.audit_writer.append([self._entry(action, entity, entity_id, patient_id,
                                                        outcome, detail)])  # fmt: skip

    def _entry(
        self,
        action: AuditAction,
        entity: str,
        entity_id: Any,
        patient_id: uuid.UUID | None,
        outcome: AuditOutcome,
        detail: dict[str, Any] | None,
    ) -> dict[str, Any]:
        return {
            "actor_kind": "robot",
            "actor_id": self.robot.id,
            "actor_role": "robot",
            "action": action,
            "entity_type": entity,
            "entity_id": None if entity_id is None else str(entity_id),
            "patient_id": patient_id,
            "outcome": outcome,
            "source_ip": self.source_ip,
            "detail": detail,
        }

    # --- messages ----------------------------------------------------------------------

    async def handle(self, text: str) -> None:
        message = msg.parse_robot_message(text)
        self.ids.check(message)
        if isinstance(message, msg.ClockReply):
            self.clock.add(message.t1, message.t2, message.t3, time.time())
            for state in self.visits.values():
                state.clock_offset = self.clock.offset
            return
        try:
            reply = await self._dispatch(message)
        except IngestRefused as exc:
            reply = msg.Error(re=message.id, code=exc.code, detail=exc.detail)
        except Exception as exc:  # a bug or a failing dependency: answer, keep the channel
            log.exception("handling a %s failed", message.type)
            reply = msg.Error(re=message.id, code="internal", detail=type(exc).__name__)
        await self.send(reply)

    async def _dispatch(self, m: Any) -> msg._Message:
        if isinstance(m, msg.OpenVisit):
            return await self.open_visit(m)
        state = self.visits.get(uuid.UUID(m.visit_id))
        if state is None:
            await self.audit(AuditAction.read, "Encounter", m.visit_id,
                             outcome=AuditOutcome.denied, detail={"message": m.type})  # fmt: skip
            raise IngestRefused("unknown-visit", "open the visit on this connection first")
        if isinstance(m, msg.OpenStream):
            host, port, salt = await self.ctx.ingest.open_stream(state, m)
            await self.audit(AuditAction.create, "Media", state.visit_id,
                             patient_id=state.patient_id, detail={"stream": m.stream})  # fmt: skip
            return msg.StreamReady(re=m.id, visit_id=m.visit_id, stream=m.stream, host=host,
                                   port=port, salt=salt.hex())  # fmt: skip
        if isinstance(m, msg.StreamEnd):
            await self.ctx.ingest.end_stream(state, m.stream)
            return msg.Ack(re=m.id)
        if isinstance(m, msg.Measurement):
            detail = await store_measurement(self.ctx, state, self._entry, m, self.clock.offset)
            return msg.Ack(re=m.id, detail=detail)
        if isinstance(m, msg.EndVisit):
            await self.end_visit(state, m)
            return msg.Ack(re=m.id)
        raise IngestRefused("invalid", f"{m.type} is not a request")

    async def open_visit(self, m: msg.OpenVisit) -> msg._Message:
        settings = self.ctx.settings
        appointment_id = uuid.UUID(m.appointment_id)
        async with self.ctx.sessions() as db:
            appt = await db.get(Appointment, appointment_id)
            now = utc(time.time())
            refusal = None
            if appt is None or appt.robot_id != self.robot.id:
                refusal = ("not-booked", "this robot is not booked on that appointment")
            elif appt.status in (AppointmentStatus.cancelled, AppointmentStatus.noshow):
                refusal = ("not-booked", f"the appointment is {appt.status.value}")
            elif not appt.starts_at - EARLY <= now <= appt.ends_at + LATE:
                refusal = ("outside-booking", "the appointment is not due now")
            elif await bedside.wrong_patient(db, appt, m.bedside):
                refusal = ("wrong-patient", "the wristband's code names another patient than "
                           "the booking's: the visit is refused")  # fmt: skip
            if refusal is not None:
                patient = appt.patient_id if appt and refusal[0] == "wrong-patient" else None
                await append_audit(db, self.ctx.keys.audit_key, **self._entry(
                    AuditAction.create, "Encounter", None, patient, AuditOutcome.denied,
                    {"appointment_id": str(appointment_id), "reason": refusal[0]}))  # fmt: skip
                await db.commit()
                return msg.Error(re=m.id, code=refusal[0], detail=refusal[1])
            assert appt is not None
            visit = await db.scalar(
                select(Encounter)
                .where(Encounter.appointment_id == appt.id)
                .order_by(Encounter.created_at)
                .limit(1)
            )
            resumed = visit is not None
            if visit is None:
                free = await self.ctx.store.free_bytes()
                if free is not None and free < settings.storage_floor_bytes:
                    await db.rollback()
                    return msg.Error(re=m.id, code="storage-full",
                                     detail="the server's storage is below its floor")  # fmt: skip
                visit = Encounter(
                    id=uuid.uuid4(),
                    appointment_id=appt.id,
                    robot_id=appt.robot_id,
                    patient_id=appt.patient_id,
                    practitioner_id=appt.practitioner_id,
                    nurse_id=appt.nurse_id,
                    status=EncounterStatus.in_progress,
                    period_start=utc(self.clock.to_server(m.started_at)),
                )
                db.add(visit)
                appt.status = AppointmentStatus.arrived
                await db.flush()
            elif visit.status != EncounterStatus.in_progress:
                visit.status = EncounterStatus.in_progress
            bedside.record(visit, appt, m.bedside, self.clock.to_server)
            await append_audit(db, self.ctx.keys.audit_key, **self._entry(
                AuditAction.update if resumed else AuditAction.create, "Encounter", visit.id,
                visit.patient_id, AuditOutcome.success,
                {"resumed": resumed, "bedside": visit.bedside_method}))  # fmt: skip
            await db.commit()
        state = self.ctx.ingest.attach(visit.id, self.robot.id, visit.patient_id,
                                       self.device_key, self.send)  # fmt: skip
        state.clock_offset = self.clock.offset
        self.visits[visit.id] = state
        return msg.VisitOpened(re=m.id, visit_id=str(visit.id), patient_id=str(visit.patient_id),
                               resumed=resumed)  # fmt: skip

    async def end_visit(self, state: VisitState, m: msg.EndVisit) -> None:
        await self.ctx.ingest.release(state)
        async with self.ctx.sessions() as db:
            visit = await db.get(Encounter, state.visit_id)
            if visit is not None:
                visit.status = EncounterStatus.completed
                visit.duration_s = max(0.0, (utc(time.time()) - visit.period_start).total_seconds())
                if visit.appointment_id is not None:
                    appt = await db.get(Appointment, visit.appointment_id)
                    if appt is not None:
                        appt.status = AppointmentStatus.fulfilled
                await append_audit(db, self.ctx.keys.audit_key, **self._entry(
                    AuditAction.update, "Encounter", visit.id, visit.patient_id,
                    AuditOutcome.success, {"ended": True, "frames": m.frames}))  # fmt: skip
                await db.commit()
        await self.ctx.completion.expect(state.visit_id, dict(m.frames))

    async def probe_clock(self) -> None:
        """NTP-style probes: three quick ones, then one every few seconds."""
        n = 0
        while not self.closed:
            with contextlib.suppress(ConnectionError, RuntimeError):
                await self.send(msg.ClockProbe(t1=time.time()))
            n += 1
            await asyncio.sleep(0.2 if n < 4 else CLOCK_PROBE_S)


async def _robot_of(ctx: ServerContext, claims: Claims | None) -> tuple[Robot, bytes] | None:
    if claims is None or claims.subject_kind != "robot":
        return None
    async with ctx.sessions() as db:
        robot = await db.get(Robot, claims.subject_id)
    if robot is None or not robot.active:
        return None
    try:
        key = unseal(ctx.keys.kek, robot.device_key_sealed, device_key_context(robot.id))
    except SealError:
        log.error("a robot's device key does not open with this server's key-encryption key")
        return None
    return robot, key


@router.websocket("/control")
async def control(ws: WebSocket) -> None:
    """The robot's control channel (bearer token of an enrolled, active robot)."""
    ctx: ServerContext = ws.app.state.ctx
    claims: Claims | None = ws.scope.get("state", {}).get("claims")
    found = await _robot_of(ctx, claims)
    if found is None:
        await ctx.audit_writer.append([{
            "actor_kind": "robot" if claims else "anonymous",
            "actor_id": claims.subject_id if claims else None, "actor_role": None,
            "action": AuditAction.execute, "entity_type": "Session", "entity_id": None,
            "outcome": AuditOutcome.denied,
            "source_ip": ws.client.host if ws.client else None,
            "detail": {"channel": "control", "reason": "not an enrolled, active robot"},
        }])  # fmt: skip
        await ws.close(code=4403)
        return
    robot, device_key = found
    await ws.accept()
    conn = Connection(ctx, ws, robot, device_key)
    await conn.audit(AuditAction.execute, "Session", detail={"channel": "control"})
    await conn.send(msg.Welcome(robot_id=str(robot.id), server_time=time.time()))
    prober = asyncio.create_task(conn.probe_clock())
    bad = 0
    try:
        while True:
            text = await ws.receive_text()
            try:
                await conn.handle(text)
                bad = 0
            except msg.ControlError as exc:
                bad += 1
                log.warning("control message refused: %s", exc.code)
                await conn.audit(AuditAction.execute, "Session", outcome=AuditOutcome.denied,
                                 detail={"channel": "control", "refused": exc.code})  # fmt: skip
                await conn.send(msg.Error(code=exc.code, detail=exc.detail))
                if bad >= 5:
                    await ws.close(code=4400)
                    return
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        conn.closed = True
        prober.cancel()
        for state in conn.visits.values():
            if state.notify == conn.send:
                state.notify = None
                if state.block is None:  # ended (or never streamed): nothing held for it
                    await ctx.ingest.detach(state.visit_id)
