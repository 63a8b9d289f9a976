"""A visit's camera stream exported as MP4: ``GET /visits/{id}/streams/{s}/export.mp4``.

H.264 (High, yuv420p) in fragmented MP4 that any player opens (:mod:`shared.codec.mp4`:
the composite units decoded, the exact ROI over the lossy layer, encoded once with
libx264; why not a remux is said there). The answer streams: one segment object opened at
a time, its units decoded and encoded in a worker thread, the MP4 bytes written so far
sent after each segment, so neither the visit nor the file is ever whole in memory; its
length is not known up front (chunked).

**Plaintext by design** (CLARIFICATIONS: a file a physician exports on purpose is
plaintext, and the export is audited): one audit entry per export, before the first byte
(``view: "export"``, ``format: "mp4"``, the stream, the unit count and index range), with
the patient's id and the break-glass flag as every records route. Access as every
records route. A stream with no key unit is 409 (nothing decodes); a segment that fails
its integrity check mid-answer is logged and the answer broken off (no final chunk), so a
client never takes a cut file for a whole one.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import uuid
from collections.abc import AsyncIterator
from fractions import Fraction
from typing import Annotated

from fastapi import APIRouter, Query, Request
from fastapi.responses import StreamingResponse

from file_server.api.downloads import MAX_INDEX, _Row, _segment, decodable_rows
from file_server.api.records import Camera, VisitId, _ctx, _record, _visible
from file_server.storage.base import BlobStore, IntegrityError
from shared.api.deps import AuditDep, ClinicianDep, DbDep
from shared.api.problems import problem_responses
from shared.codec.mp4 import MP4_MEDIA_TYPE, Mp4Stream

log = logging.getLogger(__name__)

router = APIRouter(tags=["records"], responses=problem_responses(401, 403, 404, 422))


def _encode(mp4: Mp4Stream, units: list[tuple[int, bytes]], last: bool) -> bytes:
    for index, unit in units:
        mp4.add(index, unit)
    return mp4.close() if last else mp4.take()


async def _body(
    store: BlobStore, kek: bytes, visit_id: uuid.UUID, stream: str, rows: list[_Row],
    rate: Fraction,
) -> AsyncIterator[bytes]:  # fmt: skip
    mp4 = Mp4Stream(rate)
    pos = 0
    try:
        while pos < len(rows):
            seg_id = rows[pos][6]
            plaintext = await _segment(store, kek, visit_id, rows[pos])
            units: list[tuple[int, bytes]] = []
            while pos < len(rows) and rows[pos][6] == seg_id:
                index, _, _, offset, size, sha = rows[pos][:6]
                unit = plaintext[offset : offset + size]
                if len(unit) != size or hashlib.sha256(unit).hexdigest() != sha:
                    raise IntegrityError(f"frame {index} of {stream} does not match its SHA-256")
                units.append((index, unit))
                pos += 1
            data = await asyncio.to_thread(_encode, mp4, units, pos >= len(rows))
            if data:
                yield data
    except IntegrityError as exc:
        log.error("integrity failure exporting visit %s %s: %s", visit_id, stream, exc)
        raise
    log.info("exported visit %s %s: %d frames, %d skipped, %d bytes", visit_id, stream,
             mp4.frames, mp4.skipped, mp4.bytes)  # fmt: skip


@router.get(
    "/visits/{visit_id}/streams/{stream}/export.mp4",
    response_class=StreamingResponse,
    responses={
        200: {"content": {MP4_MEDIA_TYPE: {}}, "description": "the stream as H.264 MP4"},
        **problem_responses(409),
    },
)
async def export_mp4(
    request: Request,
    visit_id: VisitId,
    stream: Camera,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
    first: Annotated[int, Query(alias="from", ge=0, le=MAX_INDEX)] = 0,
    last: Annotated[int, Query(alias="to", ge=0, le=MAX_INDEX)] = MAX_INDEX,
) -> StreamingResponse:
    """The camera stream (frames ``from`` .. ``to``) as H.264 in fragmented MP4, streamed;
    a plaintext export, audited."""
    ctx = _ctx(request)
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    rows, rate = await decodable_rows(db, visit.id, stream, first, last)
    await _record(audit, visit, flagged, reason, view="export", format="mp4", stream=stream,
                  units=len(rows), first=rows[0][0], last=rows[-1][0])  # fmt: skip
    camera = stream.rsplit("-", 1)[1]
    return StreamingResponse(
        _body(ctx.store, ctx.keys.kek, visit.id, stream, rows, rate),
        media_type=MP4_MEDIA_TYPE,
        headers={
            "Content-Disposition": f'attachment; filename="visit-{visit.id}-camera-{camera}.mp4"',
            "Cache-Control": "no-store",
            "X-Units": str(len(rows)),
        },
    )
