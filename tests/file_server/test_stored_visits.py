"""Store and forward: a visit is marked stored once every unit its robot captured is held,
and ``GET /stored-visits`` tells the care team (a long poll woken by the completion).

The stored visit of :mod:`tests.file_server.test_records_api` holds camera-2 units 10..14;
its robot "captured" 0..14, so units 0..9 are still to come (as if uploaded later).
"""

from __future__ import annotations

import asyncio
import hashlib
import time
import uuid
from datetime import timedelta

import pytest
from sqlalchemy import select

from file_server.completion import missing_units
from shared.db import AuditEvent, Encounter, MediaFrame
from tests.admin.world import T0
from tests.file_server.test_records_api import FIRST_INDEX, N_FRAMES, STREAM, Server, coded, server

__all__ = ["coded", "server"]

CAPTURED = FIRST_INDEX + N_FRAMES  # units 0 .. 14


async def _hold_the_rest(s: Server, v1: uuid.UUID) -> None:
    """Index units 0..9 in the visit's first segment (what a later upload would add)."""
    async with s.ctx.sessions() as db:
        seg = await db.scalar(
            select(MediaFrame.segment_id).where(MediaFrame.encounter_id == v1).limit(1)
        )
        for i in range(FIRST_INDEX):
            db.add(MediaFrame(segment_id=seg, encounter_id=v1, stream=STREAM, frame_index=i,
                              captured_at=T0 - timedelta(seconds=1 - i / 100),
                              sha256=hashlib.sha256(bytes([i])).hexdigest(), live=False,
                              byte_offset=0, size_bytes=1, is_keyframe=False))  # fmt: skip
        await db.commit()


def test_missing_units() -> None:
    assert missing_units({"camera-1": 5, "audio": 3}, {"camera-1": 5, "audio": 1}) == {"audio": 2}
    assert missing_units({"camera-1": 5}, {"camera-1": 5, "camera-2": 9}) == {}
    assert missing_units({"camera-1": 0}, {}) == {}


async def test_a_visit_is_notified_once_every_unit_is_held(server: Server) -> None:
    s, v1 = server, uuid.UUID(server.world["v1"])
    empty = (await s.http.get("/stored-visits", headers=s.h("doc1"))).json()
    assert empty == {"visits": [], "cursor": None}
    # the robot ended the visit, but units 0..9 are not held yet: not stored
    assert await s.ctx.completion.expect(v1, {STREAM: CAPTURED}) is None
    assert (await s.http.get("/stored-visits", headers=s.h("doc1"))).json()["visits"] == []
    # a physician waits; the rest arrives; the wait ends with the notice, well before 30 s
    t0 = time.monotonic()
    waiting = asyncio.create_task(
        s.http.get("/stored-visits", params={"wait": "30"}, headers=s.h("doc1"))
    )
    await asyncio.sleep(0.3)
    assert not waiting.done()
    await _hold_the_rest(s, v1)
    stored_at = await s.ctx.completion.check(v1)
    assert stored_at is not None
    r = await asyncio.wait_for(waiting, 30)
    assert time.monotonic() - t0 < 20, "the poll was not woken by the completion"
    body = r.json()
    assert [v["visit"] for v in body["visits"]] == [str(v1)]
    notice = body["visits"][0]
    assert notice["frames"] == {STREAM: CAPTURED}
    assert notice["patient_id"] == s.world["p1"]
    # marked once: a later check keeps the first time
    assert await s.ctx.completion.check(v1) == stored_at
    async with s.ctx.sessions() as db:
        assert (await db.get(Encounter, v1)).stored_at == stored_at  # type: ignore[union-attr]
    # the cursor pages on: nothing after it
    again = await s.http.get("/stored-visits", params={"after": body["cursor"]},
                             headers=s.h("doc1"))  # fmt: skip
    assert again.json() == {"visits": [], "cursor": body["cursor"]}
    # the escorting nurse sees it; another physician and another nurse do not
    nurse = (await s.http.get("/stored-visits", headers=s.h("nurse1"))).json()
    assert [v["visit"] for v in nurse["visits"]] == [str(v1)]
    for who in ("doc2", "nurse2"):
        assert (await s.http.get("/stored-visits", headers=s.h(who))).json()["visits"] == []
    async with s.ctx.sessions() as db:
        query = select(AuditEvent).where(
            AuditEvent.entity_type == "Encounter", AuditEvent.entity_id == str(v1)
        )
        rows = (await db.scalars(query)).all()
    reads = [(str(e.actor_id), (e.detail or {}).get("view"), str(e.patient_id)) for e in rows]
    assert reads.count((s.world["doc1"], "stored-visits", s.world["p1"])) == 1
    assert reads.count((s.world["nurse1"], "stored-visits", s.world["p1"])) == 1


async def test_a_visit_not_ended_is_never_stored(server: Server) -> None:
    s, v1 = server, uuid.UUID(server.world["v1"])
    await _hold_the_rest(s, v1)
    assert await s.ctx.completion.check(v1) is None  # no end_visit: the robot may send more
    assert await s.ctx.completion.check(uuid.uuid4()) is None  # unknown visit


@pytest.mark.parametrize(
    "query",
    ["after=yesterday", "after=2026-12-23T00:00:00Z", "after=2026-12-23T00:00:00/not-a-uuid",
     f"after=2026-12-23T00:00:00/{uuid.UUID(int=1)}", "wait=-1", "wait=3600", "wait=soon"],
)  # fmt: skip
async def test_bad_queries_are_refused(server: Server, query: str) -> None:
    r = await server.http.get(f"/stored-visits?{query}", headers=server.h("doc1"))
    assert r.status_code == 422, r.text
    assert r.headers["content-type"] == "application/problem+json"
