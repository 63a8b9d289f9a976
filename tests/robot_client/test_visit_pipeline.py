"""The daemon's capture settings: the cameras' exact-ROI schedules, the measurement rate."""

from __future__ import annotations

import asyncio
import gc
import threading
import uuid
from pathlib import Path
from typing import Any

import pytest

from robot_client.agenda import AdminLink
from robot_client.config import RobotSettings
from robot_client.credentials import Credentials
from robot_client.daemon import VisitRun
from robot_client.pipeline import EncodedUnit
from robot_client.sources import Picture
from robot_client.spool import Spool
from shared.protocol import control as msg
from shared.security.tls import ensure_local_tls


class _Files:
    """A stand-in file source: four 64x48 cameras at 30 frames/s (never read here)."""

    fps, width, height, cameras = 30.0, 64, 48, 4
    rig: dict[str, Any] = {}


async def _visit(tmp_path: Path, **settings: Any) -> tuple[VisitRun, Spool, AdminLink]:
    key = bytes(range(32))
    ca = ensure_local_tls(tmp_path / "tls").ca_cert.read_text()
    creds = Credentials(
        uuid.uuid4(), "r", "s", key, ca, "https://127.0.0.1:9", "https://127.0.0.1:9"
    )
    config = RobotSettings(workdir=tmp_path, audio="off", sensors="off", **settings)
    admin = AdminLink(creds, creds.admin_url)
    spool = Spool(tmp_path / "spool", key)
    booking = {"id": str(uuid.uuid4()), "starts_at": "2027-03-01T09:00:00+00:00"}
    run = VisitRun(config, creds, admin, spool, _Files(), booking, creds.server_url)  # type: ignore[arg-type]
    return run, spool, admin


async def _close(run: VisitRun, spool: Spool, admin: AdminLink) -> None:
    await run.http.aclose()
    await admin.aclose()
    for pool in (run.pool, run.analysis, run.measurer, run.spool_writer):
        pool.shutdown(wait=True)
    spool.close()


@pytest.mark.parametrize(("exact_fps", "every", "offsets"), [(5.0, 6, [0, 1, 3, 4]),
                                                             (30.0, 1, [0, 0, 0, 0])])  # fmt: skip
def test_exact_schedules_shifted_apart(
    tmp_path: Path, exact_fps: float, every: int, offsets: list[int]
) -> None:
    async def main() -> None:
        run, spool, admin = await _visit(tmp_path, exact_fps=exact_fps, x264_preset="ultrafast")
        try:
            run._make_encoders()
            encoders = list(run.encoders.values())
            assert [e.exact_every for e in encoders] == [every] * 4
            assert [e.exact_offset for e in encoders] == offsets
        finally:
            await _close(run, spool, admin)

    asyncio.run(main())


def test_key_pictures_only_when_exact_fps_is_0(tmp_path: Path) -> None:
    async def main() -> None:
        run, spool, admin = await _visit(tmp_path, exact_fps=0.0)
        try:
            run._make_encoders()
            assert {e.exact_every for e in run.encoders.values()} == {30}  # the GOP
        finally:
            await _close(run, spool, admin)

    asyncio.run(main())


def test_laser_sets_measured_at_most_measure_hz_one_at_a_time(tmp_path: Path) -> None:
    async def main() -> None:
        run, spool, admin = await _visit(tmp_path, measure_hz=2.0)
        measured: list[float] = []
        release = asyncio.Event()

        async def measure(pictures: list[Picture]) -> None:
            measured.append(pictures[0].captured_at)
            await release.wait()

        run._measure = measure  # type: ignore[method-assign]

        def laser_set(t: float) -> list[Picture]:
            return [Picture((None, None, None), t, 1, 0, True)]  # type: ignore[arg-type]

        try:
            run._maybe_measure(laser_set(100.0))
            await asyncio.sleep(0)
            run._maybe_measure(laser_set(100.6))  # due, but the first is still running
            release.set()
            assert run._measure_task is not None
            await run._measure_task
            for t in (100.7, 100.9, 101.1):  # 100.7 due; the others under 0.5 s after it
                run._maybe_measure(laser_set(t))
                await asyncio.sleep(0)
                await run._measure_task
            assert measured == [100.0, 100.7]
            run._maybe_measure(laser_set(101.25))
            await run._measure_task
            assert measured == [100.0, 100.7, 101.25]
        finally:
            await _close(run, spool, admin)

    asyncio.run(main())


def test_acknowledgements_applied_in_the_spool_writer_not_on_the_loop(tmp_path: Path) -> None:
    """The server's ``stored`` message drops the payloads in the spool's writer thread (its
    transaction syncs to disk and waits for the spool's lock while a set is written: the
    event loop that sends the frames must not), in order with the sets spooled before;
    once the writer is shut down (the visit is over), on the loop."""

    async def main() -> None:
        run, spool, admin = await _visit(tmp_path)
        threads: list[str] = []
        acknowledge = spool.acknowledge

        def recording(capture_id: str, stream: str, indices: Any) -> int:
            threads.append(threading.current_thread().name)
            return acknowledge(capture_id, stream, indices)

        spool.acknowledge = recording  # type: ignore[method-assign]
        try:
            units = [EncodedUnit("camera-1", i, bytes([i]) * 100, i == 0, 100.0 + i)
                     for i in range(5)]  # fmt: skip
            spool.put_units(run.capture_id, units)
            visit = str(uuid.uuid4())
            await run._on_message(msg.Stored(visit_id=visit, stream="camera-1", ranges=[(0, 2)]))
            assert len(threads) == 1 and threads[0].startswith("spool")
            assert list(spool.pending(run.capture_id)) == [("camera-1", 3), ("camera-1", 4)]
            run.spool_writer.shutdown(wait=True)
            await run._on_message(msg.Stored(visit_id=visit, stream="camera-1", ranges=[(3, 3)]))
            assert threads[1] == threading.current_thread().name
            assert list(spool.pending(run.capture_id)) == [("camera-1", 4)]
        finally:
            await _close(run, spool, admin)

    asyncio.run(main())


def test_settle_heap_freezes_the_start_up_heap() -> None:
    """After start-up the daemon's heap is out of the collector's reach (full collections
    over it cost 70-90 ms on the event loop that sends the frames)."""
    from robot_client.cli import settle_heap

    try:
        settle_heap()
        assert gc.get_freeze_count() > 10_000
    finally:
        gc.unfreeze()
