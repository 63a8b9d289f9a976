"""One stored frame of a visit, back from the blob store: its unit, its pixels, its ROI.

A segment object holds the concatenation of its access units (sealed with
``object_id = str(segment.id)`` and ``visit_id = str(segment.encounter_id)``); a
:class:`~shared.db.MediaFrame` row names one unit's byte range in that plaintext and the
SHA-256 of the unit as the robot's encoder produced it. Every unit read is checked against
that digest (and the whole plaintext against the segment's), so damaged bytes raise
:class:`~file_server.storage.base.IntegrityError` and are never decoded or returned.

The units of a camera stream are in coding order (= index order: the robot codes without B
pictures), so decoding frame ``K`` takes the units from the latest key unit at or before
``K`` up to ``K``. Decoding runs in a worker thread; the pure part (decoding a run of
units, the y4m and PNG answers) is :mod:`shared.codec.frames`, shared with the physician's
offline viewer.
"""

from __future__ import annotations

import asyncio
import hashlib
import uuid
from collections import OrderedDict
from dataclasses import dataclass
from datetime import datetime

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import select
from sqlalchemy.ext.asyncio import AsyncSession

from file_server.storage.base import BlobMissing, BlobStore, IntegrityError
from file_server.storage.sealing import open_object
from shared.codec.composite import CompositeDecoder
from shared.codec.frames import (
    FrameNotDecodable,
    decode_run,
    frame_number,
    mask_png,
    to_png,
    to_y4m,
)
from shared.codec.lossless import CodecError
from shared.codec.lossy import MissingReference, Planes
from shared.db import MediaFrame, MediaSegment
from shared.errors import NotFoundError

__all__ = [
    "CAMERA_STREAMS",
    "DecodedFrame",
    "DecoderCache",
    "FrameCache",
    "FrameNotDecodable",
    "decode_frame",
    "load_unit",
    "mask_png",
    "to_png",
    "to_y4m",
]

#: The camera streams of a visit.
CAMERA_STREAMS = ("camera-1", "camera-2", "camera-3", "camera-4")
#: Most units decoded for one frame (a key unit at least every GOP; a guard, not a limit
#: any real stream reaches).
MAX_DECODE_UNITS = 4096


@dataclass(frozen=True)
class DecodedFrame:
    """One decoded picture of a camera stream.

    Attributes
    ----------
    planes : list of ndarray
        The 4:2:0 planes (Y, U, V), uint8.
    mask : ndarray of bool
        Luma-sized: True where the ROI was coded exactly (all False for a lossy-only frame).
    exact : bool
        Whether any sample was coded exactly.
    captured_at : datetime
        Capture time (server clock, UTC).
    key_index : int
        Index of the key unit decoding started from.
    """

    planes: Planes
    mask: NDArray[np.bool_]
    exact: bool
    captured_at: datetime
    key_index: int


async def _frame_row(db: AsyncSession, visit_id: uuid.UUID, stream: str, index: int) -> MediaFrame:
    row = await db.scalar(
        select(MediaFrame).where(
            MediaFrame.encounter_id == visit_id,
            MediaFrame.stream == stream,
            MediaFrame.frame_index == index,
        )
    )
    if row is None:
        raise NotFoundError(f"the visit holds no frame {index} of {stream}")
    return row


async def _segment_plaintext(
    db: AsyncSession, store: BlobStore, kek: bytes, segment_id: uuid.UUID
) -> bytes:
    """The opened, checked plaintext of one segment object.

    Raises
    ------
    IntegrityError
        The row or the object is missing, the object fails authentication, or its plaintext
        is not the one the segment's row names.
    """
    seg = await db.get(MediaSegment, segment_id)
    if seg is None:
        raise IntegrityError(f"segment {segment_id} is indexed but has no record")
    try:
        sealed = await store.get(seg.storage_key)
    except BlobMissing as exc:
        raise IntegrityError(f"the object of segment {seg.id} is missing from storage") from exc
    try:
        plaintext = await asyncio.to_thread(
            open_object, kek, str(seg.id), str(seg.encounter_id), sealed
        )
    except IntegrityError as exc:
        raise IntegrityError(f"the object of segment {seg.id} is damaged: {exc}") from exc
    if len(plaintext) != seg.size_bytes or hashlib.sha256(plaintext).hexdigest() != seg.sha256:
        raise IntegrityError(f"segment {seg.id} does not match its recorded size and SHA-256")
    return plaintext


def _slice_unit(plaintext: bytes, row: MediaFrame) -> bytes:
    end = row.byte_offset + row.size_bytes
    if row.byte_offset < 0 or end > len(plaintext):
        raise IntegrityError(
            f"frame {row.frame_index} of {row.stream} lies outside its segment's bytes"
        )
    unit = plaintext[row.byte_offset : end]
    if hashlib.sha256(unit).hexdigest() != row.sha256:
        raise IntegrityError(
            f"frame {row.frame_index} of {row.stream} does not match its recorded SHA-256"
        )
    return unit


async def _load_units(
    db: AsyncSession, store: BlobStore, kek: bytes, rows: list[MediaFrame]
) -> list[bytes]:
    """The checked units of ``rows``, each segment object read and opened once."""
    plaintexts: dict[uuid.UUID, bytes] = {}
    units = []
    for row in rows:
        if row.segment_id not in plaintexts:
            plaintexts[row.segment_id] = await _segment_plaintext(db, store, kek, row.segment_id)
        units.append(_slice_unit(plaintexts[row.segment_id], row))
    return units


async def load_unit(
    db: AsyncSession,
    store: BlobStore,
    kek: bytes,
    visit_id: uuid.UUID,
    stream: str,
    index: int,
) -> tuple[MediaFrame, bytes]:
    """One stored access unit, exactly as the robot's encoder produced it.

    Parameters
    ----------
    db : AsyncSession
        A database session.
    store : BlobStore
        The blob store holding the segment objects.
    kek : bytes
        The key-encryption key (``keys/kek.key``).
    visit_id : uuid.UUID
        The visit (encounter id).
    stream : str
        ``camera-1`` .. ``camera-4``, ``audio`` or ``sensors``.
    index : int
        The unit's source frame index (the manifest's ``index``).

    Returns
    -------
    tuple of (MediaFrame, bytes)
        The frame's index row and the unit's bytes (their SHA-256 checked).

    Raises
    ------
    NotFoundError
        The visit holds no such unit.
    IntegrityError
        The object is missing or damaged, or the unit's digest does not match.
    """
    row = await _frame_row(db, visit_id, stream, index)
    (unit,) = await _load_units(db, store, kek, [row])
    return row, unit


async def _run_rows(
    db: AsyncSession, visit_id: uuid.UUID, stream: str, start: int, index: int
) -> list[MediaFrame]:
    rows = await db.scalars(
        select(MediaFrame)
        .where(
            MediaFrame.encounter_id == visit_id,
            MediaFrame.stream == stream,
            MediaFrame.frame_index >= start,
            MediaFrame.frame_index <= index,
        )
        .order_by(MediaFrame.frame_index)
        .limit(MAX_DECODE_UNITS + 1)
    )
    return list(rows.all())


async def decode_frame(
    db: AsyncSession,
    store: BlobStore,
    kek: bytes,
    visit_id: uuid.UUID,
    stream: str,
    index: int,
    decoders: DecoderCache | None = None,
) -> DecodedFrame:
    """Decode frame ``index`` of a camera stream from the latest key unit at or before it.

    Parameters
    ----------
    db, store, kek, visit_id, stream, index
        As for :func:`load_unit`.
    decoders : DecoderCache, optional
        Decoders left where earlier requests stopped: one of this key unit's that stopped
        before ``index`` goes on from there (playing, stepping or scrubbing forward costs
        the units in between, not the whole run from the key unit).

    Returns
    -------
    DecodedFrame
        The planes, the exact-ROI mask and when the frame was captured.

    Raises
    ------
    NotFoundError
        The visit holds no such frame.
    FrameNotDecodable
        No key unit precedes it, a unit it depends on is missing, or the units are not
        composite pictures.
    IntegrityError
        A unit's object is missing or damaged (nothing is decoded from damaged bytes).
    """
    target = await _frame_row(db, visit_id, stream, index)
    same_stream = (MediaFrame.encounter_id == visit_id, MediaFrame.stream == stream)
    key_index = await db.scalar(
        select(MediaFrame.frame_index)
        .where(*same_stream, MediaFrame.is_keyframe, MediaFrame.frame_index <= index)
        .order_by(MediaFrame.frame_index.desc())
        .limit(1)
    )
    if key_index is None:
        raise FrameNotDecodable(f"no key unit of {stream} at or before frame {index}")
    held = decoders.take(visit_id, stream, int(key_index), index) if decoders else None
    rows = await _run_rows(db, visit_id, stream, int(key_index) if held is None else held[1] + 1,
                           index)  # fmt: skip
    if len(rows) > MAX_DECODE_UNITS:
        raise FrameNotDecodable(f"frame {index} is more than {MAX_DECODE_UNITS} units past a key")
    units = await _load_units(db, store, kek, rows)
    if held is not None and frame_number(units[0]) != held[2] + 1:  # not where it stopped
        held = None
        rows = await _run_rows(db, visit_id, stream, int(key_index), index)
        if len(rows) > MAX_DECODE_UNITS:
            raise FrameNotDecodable(
                f"frame {index} is more than {MAX_DECODE_UNITS} units past a key"
            )
        units = await _load_units(db, store, kek, rows)
    decoder = CompositeDecoder() if held is None else held[0]
    try:
        planes, mask = await asyncio.to_thread(decode_run, units, decoder)
    except MissingReference as exc:
        raise FrameNotDecodable(f"frame {index} of {stream} cannot be decoded: {exc}") from exc
    except CodecError as exc:  # digests matched, so this is not damage in storage
        raise FrameNotDecodable(f"frame {index} of {stream} is not a picture: {exc}") from exc
    if decoders is not None:
        decoders.put(visit_id, stream, int(key_index), index, frame_number(units[-1]), decoder)
    h, w = planes[0].shape
    if mask is None:
        mask = np.zeros((h, w), np.bool_)
    return DecodedFrame(planes, mask, bool(mask.any()), target.captured_at, int(key_index))


class DecoderCache:
    """Decoder states per stream, least recently used dropped first, in memory only: each
    a :class:`~shared.codec.composite.CompositeDecoder` that decoded a stream from a key
    unit up to some frame (it holds the references of that point). A decoder is taken out
    while in use, so two requests never share one; one that failed is not put back.

    Parameters
    ----------
    capacity : int, optional
        Decoders kept (a 720p x264 decoder holds a few MiB of references).
    """

    def __init__(self, capacity: int = 16) -> None:
        self.capacity = capacity
        self._items: OrderedDict[tuple[uuid.UUID, str, int], tuple[CompositeDecoder, int, int]] = (
            OrderedDict()
        )
        self.hits = self.misses = 0

    def take(
        self, visit_id: uuid.UUID, stream: str, key_index: int, index: int
    ) -> tuple[CompositeDecoder, int, int] | None:
        """A decoder of the key unit ``key_index`` that stopped before ``index`` (removed
        from the cache), with the index and the coded picture number it stopped at;
        ``None`` if there is none."""
        key = (visit_id, stream, key_index)
        found = self._items.get(key)
        if found is None or found[1] >= index:
            self.misses += 1
            return None
        self.hits += 1
        return self._items.pop(key)

    def put(
        self, visit_id: uuid.UUID, stream: str, key_index: int, index: int, number: int,
        decoder: CompositeDecoder,
    ) -> None:  # fmt: skip
        """Keep ``decoder``, which has decoded from ``key_index`` up to ``index`` (coded
        picture ``number``)."""
        key = (visit_id, stream, key_index)
        self._items[key] = (decoder, index, number)
        self._items.move_to_end(key)
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)


class FrameCache:
    """The last few decoded frames, in memory only (a frame and its mask are asked for one
    after the other; decoding from the key unit is the costly part).

    Entries are decoded from checked units and stored media never changes once indexed, so
    an entry stays right; callers check access before every lookup.

    Parameters
    ----------
    capacity : int, optional
        Frames kept (least recently used dropped first).
    """

    def __init__(self, capacity: int = 8) -> None:
        self.capacity = capacity
        self._items: OrderedDict[tuple[uuid.UUID, str, int], DecodedFrame] = OrderedDict()

    def get(self, visit_id: uuid.UUID, stream: str, index: int) -> DecodedFrame | None:
        """The cached frame, or ``None``."""
        key = (visit_id, stream, index)
        frame = self._items.get(key)
        if frame is not None:
            self._items.move_to_end(key)
        return frame

    def put(self, visit_id: uuid.UUID, stream: str, index: int, frame: DecodedFrame) -> None:
        """Keep ``frame``, dropping the least recently used beyond the capacity."""
        self._items[(visit_id, stream, index)] = frame
        self._items.move_to_end((visit_id, stream, index))
        while len(self._items) > self.capacity:
            self._items.popitem(last=False)
