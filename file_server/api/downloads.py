"""A whole stream of a visit in one answer: what ``telemed physician download`` copies.

``GET /visits/{id}/streams/{stream}/units[?from=K&to=K&download=ID]``: every stored unit of
the stream with ``from <= index <= to``, in index order, exactly as the robot's encoder
produced it, in the framing of a spool upload (:mod:`shared.protocol.upload`: ``index u32 |
flags u8 (bit 0: key) | captured_at f64 (server clock, Unix seconds) | length u32 |
unit``). The answer streams (one segment object in memory at a time) with its
``Content-Length`` known up front, ``X-Units`` the count; a client checks each unit against
the manifest's SHA-256.

Why one request per stream and not one per unit (``.../units/{k}``): a per-unit request
opens the unit's whole segment object and writes an audit entry, and a 30-minute visit holds
some 200,000 units; the measurement is in ``docs/services.md``.

Access as for every records route (``records._visible``: the care team, a live
break-glass grant, refusals audited); one audit entry per answer (``view: "units"``, the
stream, the count, the index range and the client's ``download`` id when given).
A segment that fails its integrity check mid-answer ends the answer early (the client sees
a short body and refuses the download); it is logged, and nothing damaged is sent.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import uuid
from collections.abc import AsyncIterator
from datetime import UTC, datetime
from fractions import Fraction
from typing import Annotated, cast

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse
from sqlalchemy import select
from sqlalchemy.ext.asyncio import AsyncSession

from file_server.api.records import (
    AnyStream,
    VisitId,
    _ctx,
    _record,
    _stream_rate,
    _visible,
)
from file_server.storage.base import BlobMissing, BlobStore, IntegrityError
from file_server.storage.sealing import open_object
from shared.api.deps import AuditDep, ClinicianDep, DbDep
from shared.api.problems import problem_responses
from shared.codec.frames import FrameNotDecodable
from shared.db import MediaFrame, MediaSegment
from shared.protocol.upload import UNIT_HEAD

log = logging.getLogger(__name__)

router = APIRouter(tags=["records"], responses=problem_responses(401, 403, 404, 422))

#: The media type of a stream of framed units.
UNITS_MEDIA_TYPE = "application/x-telemed-units"
#: The largest index the framing carries (u32).
MAX_INDEX = 2**32 - 1
#: The largest value of ``media_frame.frame_index`` (a 32-bit signed integer column).
_MAX_COLUMN = 2**31 - 1

# (index, key, captured_at, offset, size, sha256, segment id, storage key, segment size,
#  segment sha256)
_Row = tuple[int, bool, datetime, int, int, str, uuid.UUID, str, int, str]


def _unix(moment: datetime) -> float:
    return (moment if moment.tzinfo else moment.replace(tzinfo=UTC)).timestamp()


async def _segment(
    store: BlobStore, kek: bytes, visit_id: uuid.UUID, row: _Row
) -> bytes:  # fmt: skip
    seg_id, storage_key, size, digest = row[6], row[7], row[8], row[9]
    try:
        sealed = await store.get(storage_key)
    except BlobMissing as exc:
        raise IntegrityError(f"the object of segment {seg_id} is missing from storage") from exc
    plaintext = await asyncio.to_thread(open_object, kek, str(seg_id), str(visit_id), sealed)
    if len(plaintext) != size or hashlib.sha256(plaintext).hexdigest() != digest:
        raise IntegrityError(f"segment {seg_id} does not match its recorded size and SHA-256")
    return plaintext


async def _body(
    store: BlobStore, kek: bytes, visit_id: uuid.UUID, stream: str, rows: list[_Row]
) -> AsyncIterator[bytes]:
    """The framed units of ``rows``, one segment object opened at a time."""
    pos = 0
    try:
        while pos < len(rows):
            seg_id = rows[pos][6]
            plaintext = await _segment(store, kek, visit_id, rows[pos])
            out = bytearray()
            while pos < len(rows) and rows[pos][6] == seg_id:
                index, key, captured, offset, size, sha = rows[pos][:6]
                unit = plaintext[offset : offset + size]
                if len(unit) != size or hashlib.sha256(unit).hexdigest() != sha:
                    raise IntegrityError(
                        f"frame {index} of {stream} does not match its recorded SHA-256"
                    )
                out += UNIT_HEAD.pack(index, int(key), _unix(captured), size)
                out += unit
                pos += 1
            yield bytes(out)
    except IntegrityError as exc:
        log.error("integrity failure streaming visit %s %s: %s", visit_id, stream, exc)
        return


async def unit_rows(
    db: AsyncSession, visit_id: uuid.UUID, stream: str, first: int = 0, last: int = MAX_INDEX
) -> list[_Row]:
    """The index rows of a stream's units ``first`` .. ``last``, in index order, with
    their segments' (what :func:`_body` reads)."""
    last = min(last, _MAX_COLUMN)  # the column's range (PostgreSQL refuses a larger bound)
    first = min(first, _MAX_COLUMN)
    found = await db.execute(
        select(
            MediaFrame.frame_index,
            MediaFrame.is_keyframe,
            MediaFrame.captured_at,
            MediaFrame.byte_offset,
            MediaFrame.size_bytes,
            MediaFrame.sha256,
            MediaSegment.id,
            MediaSegment.storage_key,
            MediaSegment.size_bytes,
            MediaSegment.sha256,
        )
        .join(MediaSegment, MediaSegment.id == MediaFrame.segment_id)
        .where(
            MediaFrame.encounter_id == visit_id,
            MediaFrame.stream == stream,
            MediaFrame.frame_index >= first,
            MediaFrame.frame_index <= last,
        )
        .order_by(MediaFrame.frame_index)
    )
    return [cast(_Row, tuple(r)) for r in found.all()]


async def decodable_rows(
    db: AsyncSession, visit_id: uuid.UUID, stream: str, first: int, last: int
) -> tuple[list[_Row], Fraction]:
    """What an export of frames ``first`` .. ``last`` decodes: the units from the first key
    unit on (what precedes it cannot be decoded) and the stream's frame rate.

    Raises
    ------
    FrameNotDecodable
        No key unit in the range (409: nothing to export).
    """
    rows = await unit_rows(db, visit_id, stream, first, last)
    keys = [i for i, r in enumerate(rows) if r[1]]
    if not keys:
        raise FrameNotDecodable(f"no key unit of {stream} in frames {first}..{last}: nothing "
                                "to export")  # fmt: skip
    rate = Fraction(await _stream_rate(db, visit_id, stream)).limit_denominator(1001)
    return rows[keys[0] :], rate


@router.get(
    "/visits/{visit_id}/streams/{stream}/units",
    response_class=StreamingResponse,
    responses={
        200: {"content": {UNITS_MEDIA_TYPE: {}}, "description": "the framed units"},
    },
)
async def read_units(
    request: Request,
    visit_id: VisitId,
    stream: AnyStream,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
    first: Annotated[int, Query(alias="from", ge=0, le=MAX_INDEX)] = 0,
    last: Annotated[int, Query(alias="to", ge=0, le=MAX_INDEX)] = MAX_INDEX,
    download: Annotated[uuid.UUID | None, Query(description="the client's download id")] = None,
) -> StreamingResponse:
    """Every stored unit of the stream from index ``from`` to ``to``, in index order, in
    the spool upload's framing (``X-Units``: how many)."""
    ctx = _ctx(request)
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    rows = await unit_rows(db, visit.id, stream, first, last)
    length = sum(UNIT_HEAD.size + r[4] for r in rows)
    detail: dict[str, object] = {"view": "units", "stream": stream, "units": len(rows)}
    if rows:
        detail.update(first=rows[0][0], last=rows[-1][0])
    if download is not None:
        detail["download"] = str(download)
    await _record(audit, visit, flagged, reason, **detail)
    return StreamingResponse(
        _body(ctx.store, ctx.keys.kek, visit.id, stream, rows),
        media_type=UNITS_MEDIA_TYPE,
        headers={
            "Content-Length": str(length),
            "X-Units": str(len(rows)),
            "Cache-Control": "no-store",
        },
    )
