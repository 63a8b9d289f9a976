"""Units of a visit's streams, sealed into short segments that never lose an acknowledged unit.

A stream's units wait in memory (bounded) until the stream has ``segment_frames`` of them or
the oldest is ``segment_seconds`` old; then the :class:`Recorder`'s one flusher seals each due
stream's units into one object (:mod:`file_server.storage.sealing`), puts the objects
(atomic and durable), and commits their ``media_segment`` / ``media_frame`` rows in one
transaction. Only then are the units acknowledged. A crash between the put and the commit
leaves an object no row names (swept at start-up); it never leaves a row without its object.

A put or commit that fails for a reason other than a full volume or the visit's quota (an
I/O error, an object store's 5xx, a dropped database connection) is transient: the units go
back to their stream's buffer and are sealed again after a back-off (0.2 s doubling to 5 s).
Only a full volume or a spent quota refuses the visit's further units.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import time
import uuid
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime

from sqlalchemy import func, insert, select
from sqlalchemy.exc import IntegrityError as DbIntegrityError
from sqlalchemy.ext.asyncio import AsyncSession, async_sessionmaker

from file_server.storage.base import BlobStore, StorageError, StorageFull
from file_server.storage.sealing import seal_object
from shared.db import MediaFrame, MediaKind, MediaSegment

log = logging.getLogger(__name__)

#: Seconds before the first retry of a stream whose seal failed transiently; doubled per
#: failure up to :data:`RETRY_MAX_S`.
RETRY_FIRST_S = 0.2
RETRY_MAX_S = 5.0
#: Tries a stream's last units get while the recorder closes before they are left to the
#: robot's spool (it uploads them again once a server takes them).
CLOSING_TRIES = 3

#: Called with (visit id, stream, stored indices) once units are durable.
OnStored = Callable[[uuid.UUID, str, list[int]], Awaitable[None]]
#: Called with (visit id, reason) when units could not be stored (e.g. the volume is full).
OnRefused = Callable[[uuid.UUID, str], Awaitable[None]]


class QuotaExceeded(Exception):
    """A segment would take its visit past the configured quota; nothing was stored."""


@dataclass(slots=True)
class Unit:
    """One access unit of a stream, as the robot's encoder produced it."""

    index: int
    data: bytes
    key: bool
    captured_at: datetime
    rtp_timestamp: int | None
    live: bool
    sha256: str = ""

    def __post_init__(self) -> None:
        if not self.sha256:
            self.sha256 = hashlib.sha256(self.data).hexdigest()


@dataclass(slots=True)
class StreamBuffer:
    """The units of one stream waiting to be sealed, and what the stream already holds."""

    visit_id: uuid.UUID
    stream: str
    kind: MediaKind
    codec: str
    stored: dict[int, str] = field(default_factory=dict)  # index -> sha256
    pending: dict[int, Unit] = field(default_factory=dict)
    pending_bytes: int = 0
    oldest: float | None = None
    next_sequence: int = 0
    waiters: list[asyncio.Future[None]] = field(default_factory=list)
    #: The waiters of the batch being sealed now (None when none is), so a flush that finds
    #: nothing pending still waits for the units already taken.
    sealing: list[asyncio.Future[None]] | None = None
    #: Transient seal failures in a row, and when (monotonic seconds) the next try is due.
    failures: int = 0
    retry_at: float = 0.0

    def offer(self, unit: Unit) -> str:
        """``"new"``, ``"duplicate"`` (already held with the same bytes) or ``"conflict"``
        (the index is held with other bytes)."""
        known = self.stored.get(unit.index)
        if known is None and unit.index in self.pending:
            known = self.pending[unit.index].sha256
        if known is not None:
            return "duplicate" if known == unit.sha256 else "conflict"
        self.pending[unit.index] = unit
        self.pending_bytes += len(unit.data)
        if self.oldest is None:
            self.oldest = time.monotonic()
        return "new"

    def take(self) -> list[Unit]:
        units = [self.pending[i] for i in sorted(self.pending)]
        self.pending.clear()
        self.pending_bytes = 0
        self.oldest = None
        return units

    def restore(self, units: list[Unit]) -> None:
        """Put back units whose seal failed (those not stored or re-buffered meanwhile): due
        again as soon as the back-off ends."""
        for u in units:
            if u.index not in self.stored and u.index not in self.pending:
                self.pending[u.index] = u
                self.pending_bytes += len(u.data)
        if self.pending:
            self.oldest = 0.0

    def backing_off(self) -> bool:
        return time.monotonic() < self.retry_at


class Recorder:
    """Seals the streams' buffered units into segments and indexes them.

    Parameters
    ----------
    sessions : async_sessionmaker
    store : BlobStore
    kek : bytes
        The key-encryption key wrapping each object's data key.
    on_stored, on_refused : callables
        Acknowledgement and refusal hooks (the ingest tells the robot).
    segment_frames : int
        Units per segment at most.
    segment_seconds : float
        Seconds the oldest buffered unit may wait.
    max_buffer_bytes : int
        Bytes buffered over all streams at most; beyond it units are refused (the robot keeps
        them in its spool and uploads them later).
    visit_quota_bytes : int or None
        Bytes one visit may store at most (its media, plaintext); a segment that would pass it
        is refused (``"quota"``: the robot is told, keeps the units, what is stored stays).
    """

    def __init__(
        self,
        sessions: async_sessionmaker[AsyncSession],
        store: BlobStore,
        kek: bytes,
        on_stored: OnStored,
        on_refused: OnRefused,
        *,
        segment_frames: int = 32,
        segment_seconds: float = 0.5,
        max_buffer_bytes: int = 256 << 20,
        visit_quota_bytes: int | None = None,
    ) -> None:
        self.sessions = sessions
        self.store = store
        self.kek = kek
        self.on_stored = on_stored
        self.on_refused = on_refused
        self.segment_frames = segment_frames
        self.segment_seconds = segment_seconds
        self.max_buffer_bytes = max_buffer_bytes
        self.visit_quota_bytes = visit_quota_bytes
        #: Bytes each visit holds (stored segments, plaintext) and has in flight to the store.
        self.visit_bytes: dict[uuid.UUID, int] = {}
        self.streams: dict[tuple[uuid.UUID, str], StreamBuffer] = {}
        self.counts = {
            "units_stored": 0,
            "units_duplicate": 0,
            "units_refused": 0,
            "bytes_stored": 0,
            "segments": 0,
            "storage_retries": 0,
        }
        self._wake = asyncio.Event()
        self._task: asyncio.Task[None] | None = None
        self._closing = False

    # --- streams -----------------------------------------------------------------------

    async def stream(
        self, visit_id: uuid.UUID, stream: str, kind: MediaKind, codec: str
    ) -> StreamBuffer:
        """The buffer of one stream, loading what the database already holds of it."""
        buf = self.streams.get((visit_id, stream))
        if buf is not None:
            return buf
        async with self.sessions() as db:
            rows = await db.execute(
                select(MediaFrame.frame_index, MediaFrame.sha256).where(
                    MediaFrame.encounter_id == visit_id, MediaFrame.stream == stream
                )
            )
            stored = {int(i): str(s) for i, s in rows}
            seqs = await db.scalars(
                select(MediaSegment.sequence)
                .where(MediaSegment.encounter_id == visit_id, MediaSegment.stream == stream)
                .order_by(MediaSegment.sequence.desc())
                .limit(1)
            )
            last = seqs.first()
            if visit_id not in self.visit_bytes:
                held = await db.scalar(
                    select(func.coalesce(func.sum(MediaSegment.size_bytes), 0)).where(
                        MediaSegment.encounter_id == visit_id
                    )
                )
                self.visit_bytes.setdefault(visit_id, int(held or 0))
        buf = self.streams.setdefault(
            (visit_id, stream),
            StreamBuffer(visit_id, stream, kind, codec, stored, next_sequence=(last or 0) + 1),
        )
        return buf

    def buffered_bytes(self) -> int:
        return sum(b.pending_bytes for b in self.streams.values())

    def add(self, buf: StreamBuffer, unit: Unit) -> str:
        """Buffer one unit (no I/O); returns :meth:`StreamBuffer.offer`'s verdict, or
        ``"refused"`` when the buffers are full."""
        if self.buffered_bytes() + len(unit.data) > self.max_buffer_bytes:
            self.counts["units_refused"] += 1
            return "refused"
        verdict = buf.offer(unit)
        if verdict == "duplicate":
            self.counts["units_duplicate"] += 1
        if len(buf.pending) >= self.segment_frames:
            self._wake.set()
        return verdict

    async def flush(self, buf: StreamBuffer) -> None:
        """Seal what ``buf`` holds now and wait until it is durable (or refused, or put back
        after a transient failure), and until the batch of ``buf`` being sealed now, if any,
        is. A stream backing off after a failure is not waited for: its units are sealed by
        the flusher's next try, and the caller sees them not yet stored."""
        if buf.backing_off() and buf.sealing is None:
            return
        if not buf.pending:
            if buf.sealing is None:
                return
            fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            buf.sealing.append(fut)  # resolved with the batch in flight
            await fut
            return
        fut = asyncio.get_running_loop().create_future()
        buf.waiters.append(fut)
        buf.oldest = 0.0  # due at once
        self._wake.set()
        await fut

    # --- the flusher -------------------------------------------------------------------

    def start(self) -> None:
        if self._task is None:
            self._task = asyncio.create_task(self._run(), name="recorder")

    async def aclose(self) -> None:
        """Seal everything still buffered, then stop."""
        self._closing = True
        self._wake.set()
        if self._task is not None:
            await self._task
            self._task = None

    async def _run(self) -> None:
        while True:
            try:
                await asyncio.wait_for(self._wake.wait(), timeout=0.05)
            except TimeoutError:
                pass
            self._wake.clear()
            closing = self._closing
            due = [
                b
                for b in self.streams.values()
                if b.pending and not b.backing_off() and (closing or self._due(b))
            ]
            if due:
                try:
                    await self._seal(due)
                except Exception:  # never let one failure stop ingest; units stay unacked
                    log.exception("sealing %d segment(s) failed", len(due))
            if closing:
                for b in self.streams.values():
                    if b.pending and b.failures >= CLOSING_TRIES:
                        n = len(b.take())
                        waiters, b.waiters = b.waiters, []
                        for fut in waiters:  # a flush that came during the last try
                            if not fut.done():
                                fut.set_result(None)
                        log.error("%d unit(s) of %s left unstored at close (storage errors): "
                                  "the robot's spool keeps them", n, b.stream)  # fmt: skip
                if not any(b.pending for b in self.streams.values()):
                    return

    def _due(self, buf: StreamBuffer) -> bool:
        if len(buf.pending) >= self.segment_frames:
            return True
        return buf.oldest is not None and time.monotonic() - buf.oldest >= self.segment_seconds

    async def _seal(self, due: list[StreamBuffer]) -> None:
        batches = [(buf, buf.take(), buf.waiters) for buf in due]
        for buf, _, waiters in batches:
            buf.waiters = []
            buf.sealing = waiters
        try:
            await self._seal_batches(batches)
        finally:  # waiters never hang, even when sealing failed (the units stay unacked)
            for buf, _, waiters in batches:
                buf.sealing = None
                for fut in waiters:
                    if not fut.done():
                        fut.set_result(None)

    async def _seal_batches(
        self, batches: list[tuple[StreamBuffer, list[Unit], list[asyncio.Future[None]]]]
    ) -> None:
        written: list[tuple[StreamBuffer, list[Unit], MediaSegment]] = []
        refused: list[tuple[StreamBuffer, str]] = []
        results = await asyncio.gather(
            *(self._put(buf, units) for buf, units, _ in batches), return_exceptions=True
        )
        for (buf, units, _), result in zip(batches, results, strict=True):
            if isinstance(result, MediaSegment):
                written.append((buf, units, result))
            elif isinstance(result, QuotaExceeded):
                refused.append((buf, "quota"))
                self.counts["units_refused"] += len(units)
            elif isinstance(result, StorageFull):
                refused.append((buf, "storage-full"))
                self.counts["units_refused"] += len(units)
            else:
                self._retry_later(buf, units, result)
        if written:
            try:
                await self._index(written)
            except Exception as exc:  # e.g. the database connection dropped
                written = await self._unindexed(written, exc)
        for buf, units, seg in written:
            buf.failures, buf.retry_at = 0, 0.0
            indices = [u.index for u in units if buf.stored.get(u.index) == u.sha256]
            self.counts["units_stored"] += len(indices)
            self.counts["bytes_stored"] += seg.size_bytes
            self.counts["segments"] += 1
            await self.on_stored(buf.visit_id, buf.stream, indices)
        for buf, reason in refused:
            await self.on_refused(buf.visit_id, reason)

    async def _unindexed(
        self, written: list[tuple[StreamBuffer, list[Unit], MediaSegment]], error: Exception
    ) -> list[tuple[StreamBuffer, list[Unit], MediaSegment]]:
        """After a failed index commit: the segments indexed all the same (committed one by
        one before the failure, or by a commit whose reply was lost: its row is there), and
        the others' objects deleted and their units put back for a retry. Where the database
        cannot say which segments it holds, every object is kept (an object no row names is
        swept at start-up; a row without its object would lose acknowledged units)."""
        try:
            async with self.sessions() as db:
                ids = [seg.id for _, _, seg in written]
                held = set(
                    await db.scalars(select(MediaSegment.id).where(MediaSegment.id.in_(ids)))
                )
        except Exception:
            held = None
        done = []
        for buf, units, seg in written:
            if held is not None and seg.id in held:
                for u in units:
                    buf.stored[u.index] = u.sha256
            if all(buf.stored.get(u.index) == u.sha256 for u in units):
                done.append((buf, units, seg))
                continue
            if held is not None:  # no row names it
                await self._discard(buf, seg)
            self._retry_later(buf, units, error)
        return done

    async def _discard(self, buf: StreamBuffer, seg: MediaSegment) -> None:
        """Delete the object of a segment no row names, and give its bytes back to the
        visit's quota (once: a discarded segment counts 0 bytes)."""
        self.visit_bytes[buf.visit_id] -= seg.size_bytes
        seg.size_bytes = 0
        try:
            await self.store.delete(seg.storage_key)
        except Exception:  # an orphan object: swept at the next start-up
            log.warning("could not delete an unindexed object of %s", buf.stream)

    def _retry_later(self, buf: StreamBuffer, units: list[Unit], error: BaseException) -> None:
        """A transient seal failure: the units back to ``buf``, its next try backed off."""
        buf.restore(units)
        buf.failures += 1
        buf.retry_at = time.monotonic() + min(RETRY_MAX_S, RETRY_FIRST_S * 2 ** (buf.failures - 1))
        self.counts["storage_retries"] += 1
        if buf.failures == 1 or buf.failures % 10 == 0:  # the store's words; a database
            # error only by name (its text can hold the statement's parameters)
            detail = str(error) if isinstance(error, StorageError) else type(error).__name__
            log.error("sealing %d unit(s) of %s failed (try %d, retrying): %s",
                      len(units), buf.stream, buf.failures, detail)  # fmt: skip

    async def _put(self, buf: StreamBuffer, units: list[Unit]) -> MediaSegment:
        seg_id = uuid.uuid4()
        plaintext = b"".join(u.data for u in units)
        held = self.visit_bytes.get(buf.visit_id, 0)
        if self.visit_quota_bytes is not None and held + len(plaintext) > self.visit_quota_bytes:
            raise QuotaExceeded(f"visit {buf.visit_id} would pass its quota")
        self.visit_bytes[buf.visit_id] = held + len(plaintext)  # taken now: puts run at once
        try:
            return await self._put_sealed(buf, units, seg_id, plaintext)
        except BaseException:
            self.visit_bytes[buf.visit_id] -= len(plaintext)
            raise

    async def _put_sealed(
        self, buf: StreamBuffer, units: list[Unit], seg_id: uuid.UUID, plaintext: bytes
    ) -> MediaSegment:
        sealed = await asyncio.to_thread(
            seal_object, self.kek, str(seg_id), str(buf.visit_id), plaintext
        )
        sequence = buf.next_sequence
        buf.next_sequence += 1
        key = f"visits/{buf.visit_id}/{buf.stream}/{sequence:08d}-{seg_id.hex}.tso"
        await self.store.put(key, sealed)
        return MediaSegment(
            id=seg_id,
            encounter_id=buf.visit_id,
            kind=buf.kind,
            stream=buf.stream,
            sequence=sequence,
            codec=buf.codec,
            container="tso",
            starts_at=units[0].captured_at,
            ends_at=units[-1].captured_at,
            storage_key=key,
            size_bytes=len(plaintext),
            sha256=hashlib.sha256(plaintext).hexdigest(),
        )

    async def _index(self, written: list[tuple[StreamBuffer, list[Unit], MediaSegment]]) -> None:
        try:
            await self._commit(written)
        except DbIntegrityError:
            # another process stored some of these units first: index one segment at a time
            for item in written:
                await self._index_one(*item)

    async def _commit(self, written: list[tuple[StreamBuffer, list[Unit], MediaSegment]]) -> None:
        """The segments' and their units' rows in one transaction; the units marked stored."""
        rows = []
        for _, units, seg in written:
            offset = 0
            for u in units:
                rows.append(
                    {
                        "segment_id": seg.id,
                        "encounter_id": seg.encounter_id,
                        "stream": seg.stream,
                        "frame_index": u.index,
                        "captured_at": u.captured_at,
                        "rtp_timestamp": u.rtp_timestamp,
                        "byte_offset": offset,
                        "size_bytes": len(u.data),
                        "is_keyframe": u.key,
                        "sha256": u.sha256,
                        "live": u.live,
                    }
                )
                offset += len(u.data)
        async with self.sessions() as db:
            db.add_all([seg for _, _, seg in written])
            await db.flush()
            await db.execute(insert(MediaFrame), rows)
            await db.commit()
        for buf, units, _ in written:
            for u in units:
                buf.stored[u.index] = u.sha256

    async def _index_one(self, buf: StreamBuffer, units: list[Unit], seg: MediaSegment) -> None:
        """Index one segment of a batch the database refused: its units another process
        stored first are dropped from it (the object re-sealed with the others, its sequence
        number moved past the stream's last); those stored with the same bytes are
        acknowledged all the same."""
        async with self.sessions() as db:
            rows = await db.execute(
                select(MediaFrame.frame_index, MediaFrame.sha256).where(
                    MediaFrame.encounter_id == buf.visit_id, MediaFrame.stream == buf.stream
                )
            )
            held = {int(i): str(s) for i, s in rows}
            last = await db.scalar(
                select(func.max(MediaSegment.sequence)).where(
                    MediaSegment.encounter_id == buf.visit_id, MediaSegment.stream == buf.stream
                )
            )
        buf.stored.update(held)
        buf.next_sequence = max(buf.next_sequence, int(last or 0) + 1)
        fresh = [u for u in units if u.index not in held]
        clash = last is not None and seg.sequence <= int(last)
        if len(fresh) == len(units) and not clash:
            try:  # refused with the others, not for itself
                await self._commit([(buf, units, seg)])
                return
            except DbIntegrityError as exc:
                raise RuntimeError("the index refused a segment it holds nothing of") from exc
        await self._discard(buf, seg)
        if not fresh:
            return
        # re-sealed with only the fresh units, so the object holds exactly what its rows name
        seg2 = await self._put(buf, fresh)
        try:
            await self._commit([(buf, fresh, seg2)])
        except Exception:
            await self._discard(buf, seg2)
            raise


def utc(ts: float) -> datetime:
    """Unix seconds -> aware UTC datetime."""
    return datetime.fromtimestamp(ts, UTC)
