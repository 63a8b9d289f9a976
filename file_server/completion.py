"""Store and forward: when the server holds every unit of a visit, and who is told.

A visit is *stored completely* once its robot has ended it (``end_visit`` says how many
units it captured per stream: indices ``0 .. n-1``) and the server holds each of those
units, whether they arrived live or were uploaded later from the robot's spool. The moment
is written once, as ``encounter.stored_at``; a physician who was not watching live learns of
it from ``GET /stored-visits`` (:mod:`file_server.api.stored`), a long poll that this module
wakes when a visit completes on this server (other instances' completions are found by the
poll's own re-query at the end of its wait).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import uuid
from datetime import datetime

from sqlalchemy import func, select
from sqlalchemy.ext.asyncio import AsyncSession, async_sessionmaker

from shared.db import Encounter, MediaFrame
from shared.db.base import utcnow

log = logging.getLogger(__name__)


def missing_units(expected: dict[str, int], held: dict[str, int]) -> dict[str, int]:
    """Units per stream still to come: ``expected[s] - held[s]`` where positive.

    Parameters
    ----------
    expected : dict of str to int
        Units the robot captured per stream (indices ``0 .. n-1``).
    held : dict of str to int
        Units of those indices the server holds per stream (one row per index: unique).
    """
    return {s: n - held.get(s, 0) for s, n in expected.items() if n > held.get(s, 0)}


class Completion:
    """Marks visits stored completely and wakes the pollers waiting for one.

    Parameters
    ----------
    sessions : async_sessionmaker
        The records database.
    """

    def __init__(self, sessions: async_sessionmaker[AsyncSession]) -> None:
        self._sessions = sessions
        self._event = asyncio.Event()

    async def expect(self, visit_id: uuid.UUID, frames: dict[str, int]) -> datetime | None:
        """Record what the robot captured (its ``end_visit``), then :meth:`check`."""
        async with self._sessions() as db:
            visit = await db.get(Encounter, visit_id)
            if visit is None:
                return None
            visit.frames_expected = dict(frames)
            await db.commit()
        return await self.check(visit_id)

    async def check(self, visit_id: uuid.UUID) -> datetime | None:
        """Whether the visit is stored completely now: its ``stored_at`` (set here, once, the
        first time every expected unit is held), or ``None`` (not ended, or units missing)."""
        async with self._sessions() as db:
            visit = await db.get(Encounter, visit_id)
            if visit is None or visit.frames_expected is None:
                return None
            if visit.stored_at is not None:
                return visit.stored_at
            expected = {str(s): int(n) for s, n in visit.frames_expected.items()}
            held: dict[str, int] = {}
            for stream, n in expected.items():
                count = await db.scalar(
                    select(func.count())
                    .where(MediaFrame.encounter_id == visit_id)
                    .where(MediaFrame.stream == stream)
                    .where(MediaFrame.frame_index < n)
                )
                held[stream] = int(count or 0)
            missing = missing_units(expected, held)
            if missing:
                log.info("visit %s: %d units still to come", visit_id, sum(missing.values()))
                return None
            visit.stored_at = utcnow()
            stored_at = visit.stored_at
            await db.commit()
        log.info("visit %s stored completely", visit_id)
        self._wake()
        return stored_at

    def _wake(self) -> None:
        event, self._event = self._event, asyncio.Event()
        event.set()

    async def wait(self, seconds: float) -> None:
        """Return when a visit completes on this server, or after ``seconds``."""
        if seconds <= 0:
            return
        with contextlib.suppress(TimeoutError):
            await asyncio.wait_for(self._event.wait(), seconds)
