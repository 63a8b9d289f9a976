"""The live relay: the fan-out itself (no sockets), then its WebSocket on a real loopback
server: units byte for byte, key units for joiners, refusals and their audit, cut-off."""

from __future__ import annotations

import asyncio
import hashlib
import socket
import time
import uuid
from datetime import UTC, datetime
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from file_server.recorder import Unit
from file_server.relay import Relay
from shared.db import AuditEvent, Encounter, MediaFrame, MediaKind
from shared.net.media import ReceivedFrame
from shared.protocol import control as msg
from shared.protocol import live
from tests.file_server.live_server import LiveServer, code_pictures, live_server

__all__ = ["live_server"]

VISIT = uuid.uuid4()


def _unit(index: int, key: bool, size: int = 100) -> Unit:
    data = bytes([index % 256]) * size
    return Unit(index, data, key, datetime.fromtimestamp(1_800_000_000 + index / 15, UTC), None,
                True)  # fmt: skip


class Pushes:
    """A stand-in for ``Ingest.push``: the requests the relay sent to the robot."""

    def __init__(self) -> None:
        self.requests: list[msg.Request] = []

    async def __call__(self, visit_id: uuid.UUID, request: msg.Request) -> bool:
        self.requests.append(request)
        return True


async def _drain(sub: Any) -> list[bytes | str]:
    out = []
    while sub.queued or sub._queue:
        item = await sub.next()
        assert item is not None
        out.append(item)
    return out


# --- the fan-out, in memory ---------------------------------------------------------------


async def test_joiner_starts_at_a_key_unit_and_asks_for_one() -> None:
    pushes = Pushes()
    relay = Relay(pushes, max_units=8, key_interval_s=0.0)
    sub = relay.subscribe(VISIT, "camera-1")
    await asyncio.sleep(0)
    assert [(r.what, r.stream, r.visit_id) for r in pushes.requests] == [
        ("key_frame", "camera-1", str(VISIT))
    ]
    for i in range(3):
        relay.offer(VISIT, "camera-1", _unit(i, key=False))
    assert sub.queued == 0 and sub.waited == 3 and sub.dropped == 0
    relay.offer(VISIT, "camera-1", _unit(3, key=True))
    relay.offer(VISIT, "camera-1", _unit(4, key=False))
    got = [live.parse_unit(m) for m in await _drain(sub) if isinstance(m, bytes)]
    assert [(u.index, u.key) for u in got] == [(3, True), (4, False)]
    assert got[0].data == _unit(3, True).data and got[0].captured_at == pytest.approx(
        1_800_000_000 + 3 / 15
    )
    relay.offer(VISIT, "camera-2", _unit(5, key=True))  # another stream: not this viewer's
    assert sub.queued == 0


async def test_audio_viewers_never_ask_the_robot_for_a_key_unit() -> None:
    """Every Opus packet is a key unit: joining the sound asks the robot for nothing."""
    pushes = Pushes()
    relay = Relay(pushes, max_units=8, key_interval_s=0.0)
    sub = relay.subscribe(VISIT, "audio")
    relay.request_key(VISIT, "audio")
    await asyncio.sleep(0)
    assert pushes.requests == []
    relay.offer(VISIT, "audio", _unit(0, key=True))
    assert sub.queued == 1


async def test_slow_viewer_skips_to_the_next_key_unit_alone() -> None:
    pushes = Pushes()
    relay = Relay(pushes, max_units=4, key_interval_s=0.0)
    slow = relay.subscribe(VISIT, "camera-1")
    fast = relay.subscribe(VISIT, "camera-1")
    fast_got: list[int] = []
    relay.offer(VISIT, "camera-1", _unit(0, key=True))
    for i in range(1, 12):
        relay.offer(VISIT, "camera-1", _unit(i, key=False))
        for item in await _drain(fast):
            assert isinstance(item, bytes)
            fast_got.append(live.parse_unit(item).index)
    await asyncio.sleep(0)
    assert slow.skips == 1 and slow.queued == 0
    assert slow.dropped == 4 + 8  # the 4 that waited, then 4..11 until a key unit
    assert fast_got == list(range(12))  # the fast viewer lost nothing
    assert [r.what for r in pushes.requests] == ["key_frame"] * 3  # two joins, one skip
    relay.offer(VISIT, "camera-1", _unit(12, key=True))
    items = await _drain(slow)
    assert isinstance(items[0], str)
    told = live.parse_text(items[0])
    assert told["type"] == "skipped" and told["dropped"] == slow.dropped
    assert live.parse_unit(items[1]).index == 12  # type: ignore[arg-type]
    assert relay.stats()["live_units_dropped"] == slow.dropped
    assert relay.stats()["live_viewers"] == 2
    for i in range(13, 20):  # behind again at once: it waits for a regular key unit
        relay.offer(VISIT, "camera-1", _unit(i, key=False))
        await _drain(fast)
    await asyncio.sleep(0)
    assert slow.skips == 2 and len(pushes.requests) == 3


async def test_late_units_are_not_relayed_and_the_end_reaches_viewers() -> None:
    relay = Relay(Pushes(), key_interval_s=0.0)
    sub = relay.subscribe(VISIT, "camera-1")
    for i in (0, 1, 3, 2, 4):  # 2 completed late, after 3
        relay.offer(VISIT, "camera-1", _unit(i, key=i == 0))
    relay.end(VISIT, "camera-1")
    items = []
    while (item := await sub.next()) is not None:
        items.append(item)
    assert [live.parse_unit(m).index for m in items if isinstance(m, bytes)] == [0, 1, 3, 4]
    assert sub.ended == "stream-ended"
    relay.unsubscribe(sub)
    assert relay.stats()["live_viewers"] == 0


async def test_key_requests_are_paced_per_stream() -> None:
    pushes = Pushes()
    relay = Relay(pushes, key_interval_s=0.2)
    for _ in range(5):
        relay.subscribe(VISIT, "camera-1")
    relay.subscribe(VISIT, "camera-2")
    await asyncio.sleep(0.01)
    assert sorted(r.stream or "" for r in pushes.requests) == ["camera-1", "camera-2"]
    await asyncio.sleep(0.3)  # the deferred one goes out once
    assert [r.stream for r in pushes.requests].count("camera-1") == 2
    await relay.aclose()


# --- the WebSocket, on loopback ------------------------------------------------------------


async def _open(s: LiveServer, who: str | None, **kw: Any) -> ClientConnection:
    headers = {"Authorization": f"Bearer {s.token(who)}"} if who else {}
    return await connect(kw.pop("url", s.ws_url()), additional_headers=headers,
                         open_timeout=10, **kw)  # fmt: skip


async def _refused(s: LiveServer, who: str, **kw: Any) -> tuple[int, str]:
    ws = await _open(s, who, **kw)
    with pytest.raises(ConnectionClosed) as info:
        while True:
            await asyncio.wait_for(ws.recv(), 10)
    rcvd = info.value.rcvd
    assert rcvd is not None
    return rcvd.code, rcvd.reason


async def _audit(s: LiveServer) -> list[AuditEvent]:
    async with s.ctx.sessions() as db:
        rows = await db.scalars(select(AuditEvent).where(AuditEvent.entity_type == "Media"))
        return list(rows.all())


async def test_units_reach_the_viewer_byte_for_byte(live_server: LiveServer) -> None:
    s = live_server
    coded = code_pictures(24, gop=8)
    ws = await _open(s, "doc1")
    hello = live.parse_text(str(await asyncio.wait_for(ws.recv(), 10)))
    assert hello == {"type": "hello", "visit_id": str(s.visit_id), "stream": "camera-1"}
    start = 3  # joined mid-GOP: units 3..7 are not key units, 8 is
    sent_at = time.time()
    for i in range(start, len(coded.units)):
        s.offer(i, coded.units[i], coded.keys[i])
        await asyncio.sleep(0.005)
    got: list[live.LiveUnit] = []
    while len(got) < len(coded.units) - 8:
        message = await asyncio.wait_for(ws.recv(), 10)
        assert isinstance(message, bytes)
        got.append(live.parse_unit(message))
    assert [u.index for u in got] == list(range(8, len(coded.units)))
    for u in got:
        assert hashlib.sha256(u.data).digest() == hashlib.sha256(coded.units[u.index]).digest()
        assert u.key == coded.keys[u.index]
        assert u.rtp_timestamp == u.index * 6000
        assert sent_at - 1 < u.captured_at <= u.relayed_at < time.time() + 1
    await ws.close()
    entries = [e for e in await _audit(s) if (e.detail or {}).get("view") == "live"]
    assert [(str(e.actor_id), e.outcome, str(e.patient_id)) for e in entries] == [
        (s.world["doc1"], "success", s.world["p1"])
    ]  # once per subscription, with the patient
    assert entries[0].detail == {"view": "live", "stream": "camera-1"}
    await asyncio.sleep(0.1)
    metrics = (await _metrics(s)).splitlines()
    assert "telemed_live_subscriptions_total 1.0" in metrics
    assert "telemed_live_viewers 0.0" in metrics


async def _metrics(s: LiveServer) -> str:
    import httpx

    async with httpx.AsyncClient() as http:
        return (await http.get(s.url + "/metrics")).text


async def test_who_may_not_watch(live_server: LiveServer) -> None:
    s = live_server
    for who in ("doc2", "nurse1", "admin", "robot1"):
        code, reason = await _refused(s, who)
        assert code == live.CLOSE_POLICY, (who, code, reason)
    code, reason = await _refused(s, "doc2")
    assert reason == "no such visit among those you may see"
    code, _ = await _refused(s, "doc1", url=s.ws_url(visit=str(uuid.uuid4())))
    assert code == live.CLOSE_POLICY  # an unknown visit reads like a hidden one
    code, _ = await _refused(s, "doc1", url=s.ws_url(stream="camera-9"))
    assert code == live.CLOSE_INVALID
    with pytest.raises(InvalidStatus):  # no token: the door refuses the handshake
        await _open(s, None)
    denied = [e for e in await _audit(s) if e.outcome == "denied"]
    actors = sorted(str(e.actor_id) for e in denied)
    assert actors == sorted([s.world["doc2"], s.world["doc2"], s.world["nurse1"],
                             s.world["admin"], s.world["robot1"]])  # fmt: skip
    assert all(str(e.patient_id) == s.world["p1"] and e.entity_id == s.world["v1"]
               for e in denied)  # fmt: skip
    assert all((e.detail or {}).get("view") == "live" for e in denied)
    assert not [e for e in await _audit(s) if e.outcome == "success"]
    assert s.relay.stats()["live_refused"] == 7


async def test_viewer_removed_from_the_care_team_is_cut_off(live_server: LiveServer) -> None:
    s = live_server
    h = s.world.headers["admin"]
    r = await s.admin.post(f"/patients/{s.world['p1']}/care-team", headers=h,
                           json={"practitioner_id": s.world["doc3"]})  # fmt: skip
    assert r.status_code == 201, r.text
    ws = await _open(s, "doc3")
    assert live.parse_text(str(await asyncio.wait_for(ws.recv(), 10)))["type"] == "hello"
    coded = code_pictures(2, gop=8)
    s.offer(0, coded.units[0], True)
    assert isinstance(await asyncio.wait_for(ws.recv(), 10), bytes)
    r = await s.admin.delete(f"/patients/{s.world['p1']}/care-team/{s.world['doc3']}", headers=h)
    assert r.status_code == 204, r.text
    with pytest.raises(ConnectionClosed) as info:
        while True:
            await asyncio.wait_for(ws.recv(), 5)
    assert info.value.rcvd is not None and info.value.rcvd.code == live.CLOSE_POLICY
    cut = [e for e in await _audit(s) if (e.detail or {}).get("cut_off")]
    assert [(str(e.actor_id), e.outcome, e.detail["cut_off"]) for e in cut] == [
        (s.world["doc3"], "denied", "access")
    ]
    assert s.relay.stats()["live_cut_off"] == 1


async def test_a_viewer_that_lost_sync_gets_a_key_unit_asked_for(live_server: LiveServer) -> None:
    s = live_server
    asked: list[msg.Request] = []

    async def push(visit_id: uuid.UUID, request: msg.Request) -> bool:
        asked.append(request)
        return True

    s.relay.push = push
    ws = await _open(s, "doc1", url=s.ws_url(stream="camera-3"))
    await asyncio.wait_for(ws.recv(), 10)
    await asyncio.sleep(0.05)
    assert [(r.what, r.stream) for r in asked] == [("key_frame", "camera-3")]
    await asyncio.sleep(0.25)  # past the pacing interval
    await ws.send(live.text("key_frame"))
    await ws.send("not json")  # ignored
    for _ in range(50):
        if len(asked) == 2:
            break
        await asyncio.sleep(0.02)
    assert [(r.what, r.stream) for r in asked] == [("key_frame", "camera-3")] * 2
    await ws.close()


async def _stalled(s: LiveServer, who: str, stream: str = "camera-1") -> ClientConnection:
    """A viewer that reads its ``hello`` and then nothing: a tiny receive buffer, one
    message queued at most (the client library stops reading the socket)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.connect(("127.0.0.1", s.port))
    sock.setblocking(False)
    ws = await connect(s.ws_url(stream), sock=sock, max_queue=1,
                       additional_headers={"Authorization": f"Bearer {s.token(who)}"})  # fmt: skip
    assert live.parse_text(str(await asyncio.wait_for(ws.recv(), 10)))["type"] == "hello"
    return ws


async def test_a_stalled_viewer_never_holds_back_the_recording(live_server: LiveServer) -> None:
    """Units through the ingest's own path (recorder, then relay) at 60/s, 150 kB each,
    with one viewer that stopped reading and one that reads: every unit is stored, the
    reading viewer gets every unit, the stalled one is skipped (bounded, counted)."""
    s = live_server
    ingest = s.ctx.ingest
    async with s.ctx.sessions() as db:
        visit = await db.get(Encounter, s.visit_id)
        assert visit is not None
        robot_id, patient_id = visit.robot_id, visit.patient_id
    state = ingest.attach(s.visit_id, robot_id, patient_id, bytes(32), None)
    buf = await ingest.recorder.stream(s.visit_id, "camera-1", MediaKind.video, "composite")
    stalled = await _stalled(s, "doc1")
    reader = await _open(s, "doc1")
    assert live.parse_text(str(await asyncio.wait_for(reader.recv(), 10)))["type"] == "hello"
    rng = np.random.default_rng(5)
    units = [rng.bytes(150_000) for _ in range(120)]
    got: list[live.LiveUnit] = []
    told: list[str] = []

    async def read() -> None:
        while len(got) < len(units):
            message = await reader.recv()
            if isinstance(message, bytes):
                got.append(live.parse_unit(message))
            else:
                told.append(message)

    reading = asyncio.create_task(read())
    for i, data in enumerate(units):
        now = time.time()
        frame = ReceivedFrame(data, i, i % 10 == 0, i * 1500, now, now, True)
        ingest._live(state, buf, frame)
        await asyncio.sleep(1 / 60)
    await asyncio.wait_for(reading, 30)
    await ingest.recorder.flush(buf)
    async with s.ctx.sessions() as db:
        rows = (
            await db.execute(
                select(MediaFrame.frame_index, MediaFrame.sha256).where(
                    MediaFrame.encounter_id == s.visit_id, MediaFrame.stream == "camera-1"
                )
            )
        ).all()
    want = {i: hashlib.sha256(u).hexdigest() for i, u in enumerate(units)}
    assert {int(i): str(h) for i, h in rows} == want  # all stored, byte for byte
    assert [u.index for u in got] == list(range(len(units))) and not told
    assert all(hashlib.sha256(u.data).hexdigest() == want[u.index] for u in got)
    stats = s.relay.stats()
    assert stats["live_skips"] >= 1 and stats["live_units_dropped"] > 0
    assert stats["live_viewers"] == 2
    (slow,) = [
        sub for sub in s.relay._subs[(s.visit_id, "camera-1")] if sub.dropped
    ]  # the stalled one, holding at most its bounded queue
    assert slow.queued <= s.ctx.settings.live_queue_units
    stalled.transport.abort()
    await asyncio.wait_for(stalled.wait_closed(), 10)
    await reader.close()


async def test_flush_waits_for_the_batch_already_being_sealed(live_server: LiveServer) -> None:
    """A flush that finds nothing pending, because the recorder already took the units into
    a seal still in flight, returns only once that seal is durable (it returned at once, and
    the stalled-viewer test above lost its last segment's rows on a slower PostgreSQL)."""
    s = live_server
    recorder = s.ctx.ingest.recorder
    buf = await recorder.stream(s.visit_id, "camera-2", MediaKind.video, "composite")
    store, release, entered = recorder.store, asyncio.Event(), asyncio.Event()
    real_put = store.put

    async def held_put(key: str, data: bytes) -> None:  # the real volume, once released
        entered.set()
        await release.wait()
        await real_put(key, data)

    store.put = held_put  # type: ignore[method-assign]
    try:
        now = datetime.now(UTC)
        for i in range(3):
            recorder.add(buf, Unit(i, bytes([i]) * 1000, i == 0, now, None, True))
        sealing = asyncio.create_task(recorder.flush(buf))
        await asyncio.wait_for(entered.wait(), 10)  # the units are taken, their put is held
        assert not buf.pending and buf.sealing is not None
        flushed = asyncio.create_task(recorder.flush(buf))
        await asyncio.sleep(0.3)
        assert not flushed.done()  # waits for the batch in flight
        release.set()
        await asyncio.wait_for(asyncio.gather(sealing, flushed), 20)
        async with s.ctx.sessions() as db:
            rows = (
                await db.scalars(
                    select(MediaFrame.frame_index).where(
                        MediaFrame.encounter_id == s.visit_id, MediaFrame.stream == "camera-2"
                    )
                )
            ).all()
        assert sorted(rows) == [0, 1, 2] and buf.sealing is None
    finally:
        store.put = real_put  # type: ignore[method-assign]
