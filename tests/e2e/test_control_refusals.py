"""What the file server refuses on its control channel and media ports, against the real
processes: a robot not booked on the encounter, a revoked robot, a wrong device key, replayed
and malformed control messages. Each is refused, audited, and nothing is stored."""

from __future__ import annotations

import asyncio
import json
import os
import sqlite3
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import websockets

from robot_client.agenda import AdminLink
from robot_client.credentials import load_credentials
from shared.net.control import ControlClient, ControlRefused
from shared.net.media import MediaSender
from shared.protocol import control as msg
from tests.e2e.hospital import ADMIN_PW, DOCTOR_PW, Hospital

pytestmark = pytest.mark.slow


async def _pushed(_: Any) -> None:
    return None


async def _client(
    h: Hospital, robot: int, handler: Any = _pushed
) -> tuple[ControlClient, AdminLink]:
    creds = load_credentials(h.ids["robots"][robot]["credentials"])
    admin = AdminLink(creds, h.admin_url)
    token = await admin.token()
    url = h.server_url.replace("https://", "wss://") + "/control"
    client = ControlClient(url, token, creds.ssl_context(), handler)
    await client.connect()
    return client, admin


def _db(h: Hospital) -> sqlite3.Connection:
    return sqlite3.connect(h.env["TELEMED_DATABASE_URL"].removeprefix("sqlite+aiosqlite:///"))


def _audit(h: Hospital) -> list[tuple[str, str, str]]:
    db = _db(h)
    try:
        rows = db.execute("SELECT entity_type, outcome, detail FROM audit_event").fetchall()
    finally:
        db.close()
    return [(str(e), str(o), str(d)) for e, o, d in rows]


@pytest.mark.parametrize("backend", ["sqlite"])
def test_refusals(tmp_path: Path, db_url: str) -> None:
    h = Hospital(tmp_path, database_url=db_url)
    try:
        h.setup(robots=2)
        h.start_admin()
        h.start_server()
        appointment = h.book(0)
        asyncio.run(_scenario(h, appointment))
        assert h.procs["server"].poll() is None  # none of it stopped the server
        assert httpx.get(h.server_url + "/health", verify=h.tls()).status_code == 200
        audit = _audit(h)
        denied = [(e, d) for e, o, d in audit if o == "denied"]
        assert any(e == "Encounter" and "not-booked" in d for e, d in denied)
        assert any(e == "Session" and "replay" in d for e, d in denied)
        assert any(e == "Session" and "malformed" in d for e, d in denied)
        # the revoked robot: its sign-in ended at once (the door refuses its old token) and
        # a new sign-in is refused and audited
        assert any(e == "Session" and o == "failure" and "E2E-ROBOT-1" in d for e, o, d in audit)
        db = _db(h)
        try:
            assert db.execute("SELECT count(*) FROM media_frame").fetchone() == (0,)
        finally:
            db.close()
    finally:
        h.stop()


async def _scenario(h: Hospital, appointment: str) -> None:
    # robot 1 is not booked on robot 0's appointment
    other, other_admin = await _client(h, 1)
    with pytest.raises(ControlRefused) as refused:
        await other.request(msg.OpenVisit, appointment_id=appointment, started_at=time.time())
    assert refused.value.code == "not-booked"
    await other.aclose()

    # robot 0 opens its visit and a stream, then sends media under a wrong device key
    pushed: asyncio.Queue[Any] = asyncio.Queue()
    mine, admin = await _client(h, 0, pushed.put)
    opened = await mine.request(msg.OpenVisit, appointment_id=appointment, started_at=time.time())

    # the physician redraws the ROI: the request reaches the robot over its channel
    async with httpx.AsyncClient(base_url=h.admin_url, verify=h.tls()) as c:
        r = await c.post("/auth/token", data={"grant_type": "password", "username": "dr.e2e",
                                               "password": DOCTOR_PW})  # fmt: skip
        doctor = {"Authorization": f"Bearer {r.json()['access_token']}"}
    async with httpx.AsyncClient(base_url=h.server_url, verify=h.tls()) as c:
        polygon = [[10, 10], [60, 10], [60, 40]]
        body = {"what": "roi", "stream": "camera-2", "polygon": polygon}
        r = await c.post(f"/visits/{opened.visit_id}/requests", headers=doctor, json=body)
        assert r.status_code == 202, r.text
        request = await asyncio.wait_for(pushed.get(), 10)
        assert isinstance(request, msg.Request) and request.what == "roi"
        assert request.stream == "camera-2" and [list(p) for p in request.polygon] == polygon
        bad = await c.post(f"/visits/{opened.visit_id}/requests", headers=doctor,
                           json={"what": "roi"})  # fmt: skip
        assert bad.status_code == 422 and bad.headers["content-type"].startswith(
            "application/problem+json"
        )
    ready = await mine.request(
        msg.OpenStream, visit_id=opened.visit_id, stream="camera-1", first_index=0,
        codec="x264", width=64, height=48, fps=30.0,
    )  # fmt: skip
    sender = MediaSender((ready.host, ready.port), os.urandom(32), salt=bytes.fromhex(ready.salt))
    await sender.start()
    for i in range(30):
        sender.send(os.urandom(3000), i == 0, time.time(), i)
        await asyncio.sleep(1 / 30)
    await sender.aclose(drain=0.3)
    await mine.request(msg.StreamEnd, visit_id=opened.visit_id, stream="camera-1", last_index=29)

    # replayed and malformed control messages on a raw connection
    token = await admin.token()
    url = h.server_url.replace("https://", "wss://") + "/control"
    ssl_context = load_credentials(h.ids["robots"][0]["credentials"]).ssl_context()
    async with websockets.connect(
        url, additional_headers={"Authorization": f"Bearer {token}"}, ssl=ssl_context
    ) as ws:
        assert json.loads(await ws.recv())["type"] == "welcome"
        frame = json.dumps({"type": "stream_end", "id": 7, "visit_id": opened.visit_id,
                            "stream": "camera-2", "last_index": 0})  # fmt: skip
        await ws.send(frame)
        first = await _reply(ws)
        assert first["type"] in ("ack", "error") and first.get("re") == 7
        await ws.send(frame)  # the same request again: a replay
        assert (await _reply(ws))["code"] == "replay"
        await ws.send("{not json")
        assert (await _reply(ws))["code"] == "malformed"
        await ws.send(json.dumps({"type": "open_visit", "id": 9, "appointment_id": "x"}))
        assert (await _reply(ws))["code"] == "invalid"
    await mine.aclose()

    # a revoked robot: its token from before the revocation no longer opens the channel
    token1 = await other_admin.token()
    async with httpx.AsyncClient(base_url=h.admin_url, verify=h.tls()) as c:
        r = await c.post("/auth/token", data={"grant_type": "password", "username": "admin",
                                               "password": ADMIN_PW})  # fmt: skip
        headers = {"Authorization": f"Bearer {r.json()['access_token']}"}
        robot1 = h.ids["robots"][1]["id"]
        assert (await c.patch(f"/robots/{robot1}", json={"active": False},
                              headers=headers)).status_code == 200  # fmt: skip
    with pytest.raises(websockets.InvalidStatus):
        async with websockets.connect(
            url, additional_headers={"Authorization": f"Bearer {token1}"}, ssl=ssl_context
        ) as ws:
            await ws.recv()
    other_admin._token = None  # sign in again: refused now
    with pytest.raises(Exception, match="refused"):
        await other_admin.token()
    await admin.aclose()
    await other_admin.aclose()


async def _reply(ws: Any) -> dict[str, Any]:
    while True:
        m = json.loads(await asyncio.wait_for(ws.recv(), 10))
        if m["type"] != "clock_probe":
            return dict(m)
