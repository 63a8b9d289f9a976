"""A transient storage failure refuses nothing: the recorder puts the units back, seals them
again after a back-off, and the visit goes on; only a full volume or a spent quota refuses
(``tests/e2e/test_visit.py``). The fault is the real volume's: its ``visits`` folder turned
into a plain file, so every put fails in ``mkdir`` as a broken mount would, then put back."""

from __future__ import annotations

import asyncio
import logging
import os
import time
from pathlib import Path

import pytest
from sqlalchemy import func, select, text

from file_server.ingest import Ingest, VisitState
from file_server.recorder import Recorder, Unit, utc
from shared.db import Encounter, MediaFrame, MediaKind, MediaSegment
from tests.file_server.live_server import LiveServer, live_server

__all__ = ["live_server"]

STREAM = "camera-1"


def _units(first: int, n: int) -> list[tuple[int, bytes, bool, float]]:
    """``n`` units from index ``first`` as the robot's spool uploads them."""
    now = time.time()
    return [(i, os.urandom(300 + i), i % 10 == 0, now + i / 15) for i in range(first, first + n)]


class BrokenVolume:
    """The volume's ``objects/visits`` folder swapped for a plain file while in the block."""

    def __init__(self, storage: Path) -> None:
        self.visits = storage / "objects" / "visits"
        self.away = storage / "objects" / "visits.away"

    def __enter__(self) -> BrokenVolume:
        if self.visits.exists():
            self.visits.rename(self.away)
        self.visits.write_bytes(b"not a folder")
        return self

    def __exit__(self, *exc: object) -> None:
        self.visits.unlink()
        if self.away.exists():
            self.away.rename(self.visits)


async def _stored(live: LiveServer) -> int:
    async with live.ctx.sessions() as db:
        n = await db.scalar(
            select(func.count())
            .select_from(MediaFrame)
            .where(MediaFrame.encounter_id == live.visit_id, MediaFrame.stream == STREAM)
        )
    return int(n or 0)


async def _attach(live: LiveServer, ingest: Ingest) -> VisitState:
    async with live.ctx.sessions() as db:
        visit = await db.get(Encounter, live.visit_id)
        assert visit is not None
        robot_id, patient_id = visit.robot_id, visit.patient_id
    return ingest.attach(live.visit_id, robot_id, patient_id, os.urandom(32), None)


async def test_a_transient_storage_error_is_retried_and_refuses_nothing(
    live_server: LiveServer, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    ingest, recorder = live_server.ctx.ingest, live_server.ctx.ingest.recorder
    state = await _attach(live_server, ingest)
    first = await ingest.upload(state, STREAM, _units(0, 12))
    assert first["stored"] == [(0, 11)]
    caplog.set_level(logging.ERROR, "file_server.recorder")
    batch = _units(12, 20)
    with BrokenVolume(tmp_path / "storage"):
        during = await ingest.upload(state, STREAM, batch)
        assert during["stored"] == [] and during["refused"] == []  # not stored, not refused
        assert state.refused is None
        again = await ingest.upload(state, STREAM, batch)
        assert again["stored"] == [] and again["duplicates"] == 20  # held, not yet stored
        assert state.refused is None
        await asyncio.sleep(0.5)  # the flusher's retries fail too, and back off
        retries = recorder.counts["storage_retries"]
        assert retries >= 2
        assert await _stored(live_server) == 12
    assert "failed (try 1, retrying)" in caplog.text
    for _ in range(150):  # the back-off is 5 s at most: the flusher seals them within 15 s
        if await _stored(live_server) >= 32:
            break
        await asyncio.sleep(0.1)
    assert await _stored(live_server) == 32
    after = await ingest.upload(state, STREAM, batch)
    assert after["stored"] == [(12, 31)] and after["duplicates"] == 20
    assert recorder.counts["units_refused"] == 0
    later = await ingest.upload(state, STREAM, _units(32, 5))
    assert later["stored"] == [(32, 36)]


async def test_closing_during_an_outage_ends_and_leaves_the_units_to_the_spool(
    live_server: LiveServer, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    ingest, recorder = live_server.ctx.ingest, live_server.ctx.ingest.recorder
    state = await _attach(live_server, ingest)
    caplog.set_level(logging.ERROR, "file_server.recorder")
    with BrokenVolume(tmp_path / "storage"):
        during = await ingest.upload(state, STREAM, _units(0, 8))
        assert during["stored"] == [] and state.refused is None
        started = time.monotonic()
        await asyncio.wait_for(recorder.aclose(), 30)  # it does not wait on the outage
        assert time.monotonic() - started < 10
    assert "left unstored at close" in caplog.text
    assert await _stored(live_server) == 0
    assert not any(b.pending for b in recorder.streams.values())


_BLOCK = {
    "sqlite": [
        "CREATE TRIGGER telemed_test_block BEFORE INSERT ON media_frame "
        "BEGIN SELECT RAISE(ABORT, 'index blocked'); END"
    ],
    "postgresql": [
        "CREATE FUNCTION telemed_test_block() RETURNS trigger LANGUAGE plpgsql AS "
        "$$ BEGIN RAISE EXCEPTION 'index blocked'; END $$",
        "CREATE TRIGGER telemed_test_block BEFORE INSERT ON media_frame "
        "FOR EACH ROW EXECUTE FUNCTION telemed_test_block()",
    ],
}
_UNBLOCK = {
    "sqlite": ["DROP TRIGGER telemed_test_block"],
    "postgresql": [
        "DROP TRIGGER telemed_test_block ON media_frame",
        "DROP FUNCTION telemed_test_block()",
    ],
}


async def _ddl(live: LiveServer, statements: list[str]) -> None:
    async with live.ctx.sessions() as db:
        for sql in statements:
            await db.execute(text(sql))
        await db.commit()


async def test_a_failed_index_commit_leaves_no_object_and_is_retried(
    live_server: LiveServer, tmp_path: Path, backend: str
) -> None:
    """The database refusing the index's commit (a trigger raising, as a failing server
    would): the segment's object is deleted (no object without rows), its units go back and
    are indexed once the database takes them."""
    ingest, recorder = live_server.ctx.ingest, live_server.ctx.ingest.recorder
    state = await _attach(live_server, ingest)
    folder = tmp_path / "storage" / "objects" / "visits" / str(live_server.visit_id) / STREAM
    batch = _units(0, 10)
    await _ddl(live_server, _BLOCK[backend])
    try:
        during = await ingest.upload(state, STREAM, batch)
        assert during["stored"] == [] and state.refused is None
        assert recorder.counts["storage_retries"] >= 1
        assert not list(folder.glob("*.tso"))  # the unindexed object was deleted
    finally:
        await _ddl(live_server, _UNBLOCK[backend])
    for _ in range(150):
        if await _stored(live_server) >= 10:
            break
        await asyncio.sleep(0.1)
    assert await _stored(live_server) == 10
    async with live_server.ctx.sessions() as db:
        keys = set(
            await db.scalars(
                select(MediaSegment.storage_key).where(
                    MediaSegment.encounter_id == live_server.visit_id
                )
            )
        )
    on_disk = {str(p.relative_to(tmp_path / "storage" / "objects")) for p in folder.glob("*.tso")}
    assert on_disk == keys and len(keys) >= 1  # every object named by a row, and only those
    after = await ingest.upload(state, STREAM, batch)
    assert after["stored"] == [(0, 9)]


async def test_two_servers_storing_one_stream_index_each_unit_once(
    live_server: LiveServer, tmp_path: Path
) -> None:
    """Two recorders (two server processes after a robot's fail-over) on one database and
    volume, writing the same stream: the second's segment clashes on units and on its
    sequence number; it is re-sealed with only the units the first had not stored, under
    the next free number, at once (no back-off), and each unit has one row whose object
    exists."""
    first = live_server.ctx.ingest.recorder
    acked: list[int] = []

    async def on_stored(visit: object, stream: str, indices: list[int]) -> None:
        acked.extend(indices)

    async def on_refused(visit: object, reason: str) -> None:
        raise AssertionError(f"refused: {reason}")

    second = Recorder(first.sessions, first.store, first.kek, on_stored, on_refused)
    second.start()
    try:
        a = await first.stream(live_server.visit_id, "camera-2", MediaKind.video, "composite")
        b = await second.stream(live_server.visit_id, "camera-2", MediaKind.video, "composite")
        assert a.next_sequence == b.next_sequence  # both opened before either stored
        now = time.time()
        units = {i: Unit(i, os.urandom(200 + i), i == 0, utc(now + i / 15), None, False)
                 for i in range(30)}  # fmt: skip
        for i in range(10):
            first.add(a, units[i])
        await first.flush(a)
        for i in range(5, 15):  # 5-9 the first stored already, and its sequence number
            second.add(b, units[i])
        await second.flush(b)
        assert sorted(acked) == list(range(5, 15))
        for i in range(20, 25):  # the next segment takes the next free number at once
            second.add(b, units[i])
        await second.flush(b)
        assert sorted(acked) == [*range(5, 15), *range(20, 25)]
        assert second.counts["storage_retries"] == 0
    finally:
        await second.aclose()
    async with live_server.ctx.sessions() as db:
        frames = (
            await db.execute(
                select(MediaFrame.frame_index, MediaFrame.sha256, MediaSegment.storage_key)
                .join(MediaSegment, MediaSegment.id == MediaFrame.segment_id)
                .where(
                    MediaFrame.encounter_id == live_server.visit_id, MediaFrame.stream == "camera-2"
                )  # fmt: skip
            )
        ).all()
        keys = set(
            await db.scalars(
                select(MediaSegment.storage_key).where(
                    MediaSegment.encounter_id == live_server.visit_id,
                    MediaSegment.stream == "camera-2",
                )
            )
        )
    assert sorted(f.frame_index for f in frames) == [*range(15), *range(20, 25)]
    assert all(f.sha256 == units[f.frame_index].sha256 for f in frames)
    objects = tmp_path / "storage" / "objects"
    on_disk = {str(p.relative_to(objects)) for p in objects.rglob("*.tso") if "camera-2" in str(p)}
    assert on_disk == keys  # every row's object there, no object left without a row
