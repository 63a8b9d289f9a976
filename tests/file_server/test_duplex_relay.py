"""The file server's duplex in-process (uvicorn on loopback): a care-team physician's units
reach the visit's robot byte for byte (bad messages dropped), the robot's key-picture request
reaches the physician; another physician is refused (audited), a second call is refused, a
robot end with no call waiting is refused; a physician taken off the care team is cut off,
both ends told (audited)."""

from __future__ import annotations

import asyncio
import uuid
from typing import Any

import pytest
from sqlalchemy import select
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed

from file_server.duplex import CLOSE_BUSY
from shared.db import AuditEvent
from shared.protocol import control as msg
from shared.protocol import duplex, live
from tests.file_server.live_server import LiveServer, live_server

__all__ = ["live_server"]

pytestmark = pytest.mark.parametrize("backend", ["sqlite"])


async def _open(s: LiveServer, who: str, path: str) -> ClientConnection:
    auth = {"Authorization": f"Bearer {s.token(who)}"}
    return await connect(f"ws://127.0.0.1:{s.port}{path}", open_timeout=10, additional_headers=auth)


async def _closed(ws: ClientConnection) -> tuple[int, str, list[Any]]:
    texts = []
    with pytest.raises(ConnectionClosed) as info:
        while True:
            texts.append(await asyncio.wait_for(ws.recv(), 10))
    rcvd = info.value.rcvd
    assert rcvd is not None
    return rcvd.code, rcvd.reason, texts


async def test_a_call_reaches_the_robot_and_is_cut_off(live_server: LiveServer) -> None:
    s = live_server
    v1 = s.world["v1"]
    call_path, robot_path = f"/visits/{v1}/duplex", f"/ingest/visits/{v1}/duplex"
    robot_end: asyncio.Future[ClientConnection] = asyncio.get_running_loop().create_future()
    asked: list[msg.Request] = []

    async def notify(request: Any) -> None:  # the robot's control channel
        asked.append(request)
        robot_end.set_result(await _open(s, "robot1", robot_path))

    s.ctx.ingest.attach(s.visit_id, uuid.UUID(s.world["robot1"]), uuid.UUID(s.world["p1"]),
                        bytes(32), notify)  # fmt: skip
    refused = await _closed(await _open(s, "robot1", robot_path))  # no call waits yet
    assert refused[0] == live.CLOSE_INVALID
    outsider = await _closed(await _open(s, "doc2", call_path))
    assert outsider[:2] == (live.CLOSE_POLICY, "no such visit among those you may see")
    h = s.world.headers["admin"]
    r = await s.admin.post(f"/patients/{s.world['p1']}/care-team", headers=h,
                           json={"practitioner_id": s.world["doc3"]})  # fmt: skip
    assert r.status_code == 201, r.text
    physician = await _open(s, "doc3", call_path)
    assert live.parse_text(str(await asyncio.wait_for(physician.recv(), 10)))["type"] == "hello"
    robot = await asyncio.wait_for(robot_end, 10)
    assert live.parse_text(str(await asyncio.wait_for(robot.recv(), 10)))["type"] == "hello"
    assert [(m.what, m.by) for m in asked] == [("duplex", s.world["doc3"])]
    busy = await _closed(await _open(s, "doc1", call_path))
    assert busy[0] == CLOSE_BUSY
    units = [duplex.pack(duplex.DuplexUnit("video", 0, True, 1.0, b"\x00\x00\x00\x01\x65pic")),
             duplex.pack(duplex.DuplexUnit("audio", 0, True, 1.0, b"opus"))]  # fmt: skip
    await physician.send(units[0])
    await physician.send(b"not a duplex message")  # dropped
    await physician.send(units[1])
    got = [await asyncio.wait_for(robot.recv(), 10) for _ in units]
    assert got == units
    await robot.send(live.text("key_frame"))
    assert live.parse_text(str(await asyncio.wait_for(physician.recv(), 10)))["type"] == (
        "key_frame"
    )
    r = await s.admin.delete(f"/patients/{s.world['p1']}/care-team/{s.world['doc3']}", headers=h)
    assert r.status_code == 204, r.text
    code, _, texts = await _closed(physician)
    assert code == live.CLOSE_POLICY and live.parse_text(texts[-1]) == {
        "type": "end", "reason": "cut-off"}  # fmt: skip
    rcode, _, rtexts = await _closed(robot)
    assert rcode == live.CLOSE_NORMAL and live.parse_text(rtexts[-1])["reason"] == "cut-off"
    async with s.ctx.sessions() as db:
        rows = await db.scalars(select(AuditEvent).where(AuditEvent.entity_type == "Media"))
        entries = [(str(e.actor_id), e.outcome, (e.detail or {}).get("cut_off"))
                   for e in rows.all() if (e.detail or {}).get("channel") == "duplex"]  # fmt: skip
    assert sorted(entries, key=str) == sorted([
        (s.world["doc2"], "denied", None), (s.world["doc3"], "success", None),
        (s.world["doc3"], "denied", "access")], key=str)  # fmt: skip
