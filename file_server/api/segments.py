"""A stream's stored segments, and byte ranges of each (RFC 9110 ``Range``, 206 / 416).

==========================================================  ====================================
route                                                       answer
==========================================================  ====================================
``GET /visits/{id}/streams/{s}/segments``                   the stream's segments in order:
                                                            sequence, units and their index
                                                            range, times, size, SHA-256
``GET /visits/{id}/streams/{s}/segments/{sequence}``        the segment's plaintext (its units
                                                            concatenated, as the manifest and
                                                            ``media_frame`` offsets count them)
==========================================================  ====================================

What a client needs: to resume a download cut off part way, or to fetch a long visit in
parallel, without learning the sealing. So the representation served is the segment's
*plaintext* (the robot's units back to back; ``X-First-Index`` / ``X-Last-Index`` and
the listing's ``units`` say which), never the sealed object (its bytes are worthless
without the KEK, and a range of ciphertext could not be authenticated). Its strong entity
tag is the plaintext's SHA-256 (``ETag: "<hex>"``), ``Repr-Digest`` (RFC 9530) carries it
too, so a client checks the whole it pieced together; ``If-Range`` with that tag resumes,
any other value (or a date) gets the whole segment. One range per request; several,
another unit or bad syntax are answered whole (200), as RFC 9110 allows; a range past the
end is 416 with ``Content-Range: bytes */LENGTH``.

Each answer opens the sealed object and checks it whole (AES-256-GCM authenticates the
object, not a part of it; the plaintext is checked against the recorded size and SHA-256)
before a byte of the range leaves: a damaged segment is a 500 integrity problem, audited
as a failure, never a partial answer. Segments are short (0.5 s or 32 units), so one in
memory at a time is the bound. Access as every records route; one audit entry per answer
(``view: "segments"`` or ``"segment"`` with the sequence and the range sent).
"""

from __future__ import annotations

import base64
from typing import Annotated, Any

from fastapi import APIRouter, Header, Path, Request, Response
from sqlalchemy import func, select

from file_server.api.records import AnyStream, VisitId, _ctx, _integrity_failure, _record, _visible
from file_server.frames import _segment_plaintext
from file_server.manifest import iso
from file_server.ranges import Unsatisfiable, select_range
from file_server.storage.base import IntegrityError
from shared.api.deps import AuditDep, ClinicianDep, DbDep
from shared.api.problems import problem_responses
from shared.db import MediaFrame, MediaSegment
from shared.errors import NotFoundError

router = APIRouter(tags=["records"], responses=problem_responses(401, 403, 404, 422))

Sequence = Annotated[int, Path(ge=0, le=2**62, description="the segment's sequence number")]


@router.get("/visits/{visit_id}/streams/{stream}/segments")
async def list_segments(
    visit_id: VisitId, stream: AnyStream, db: DbDep, principal: ClinicianDep, audit: AuditDep
) -> dict[str, Any]:
    """``{"visit", "stream", "segments": [{"sequence", "units", "first_index",
    "last_index", "starts_at", "ends_at", "size_bytes", "sha256"}]}`` in sequence order."""
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    rows = await db.execute(
        select(
            MediaSegment.sequence,
            MediaSegment.starts_at,
            MediaSegment.ends_at,
            MediaSegment.size_bytes,
            MediaSegment.sha256,
            func.count(MediaFrame.id),
            func.min(MediaFrame.frame_index),
            func.max(MediaFrame.frame_index),
        )
        .join(MediaFrame, MediaFrame.segment_id == MediaSegment.id)
        .where(MediaSegment.encounter_id == visit.id, MediaSegment.stream == stream)
        .group_by(MediaSegment.id)
        .order_by(MediaSegment.sequence)
    )
    segments = [
        {
            "sequence": int(seq),
            "units": int(n),
            "first_index": int(lo),
            "last_index": int(hi),
            "starts_at": iso(start),
            "ends_at": iso(end) if end is not None else None,
            "size_bytes": int(size),
            "sha256": digest,
        }
        for seq, start, end, size, digest, n, lo, hi in rows
    ]
    await _record(audit, visit, flagged, reason, view="segments", stream=stream)
    return {"visit": str(visit.id), "stream": stream, "segments": segments}


@router.get(
    "/visits/{visit_id}/streams/{stream}/segments/{sequence}",
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "the segment"},
        206: {"content": {"application/octet-stream": {}}, "description": "one byte range"},
        416: {"description": "the range is past the end (``Content-Range: bytes */N``)"},
        **problem_responses(500),
    },
)
async def read_segment(
    request: Request,
    visit_id: VisitId,
    stream: AnyStream,
    sequence: Sequence,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
    range_: Annotated[str | None, Header(alias="range")] = None,
    if_range: Annotated[str | None, Header()] = None,
) -> Response:
    """The segment's plaintext (its units back to back), whole or one ``Range``."""
    ctx = _ctx(request)
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    seg = await db.scalar(
        select(MediaSegment).where(
            MediaSegment.encounter_id == visit.id,
            MediaSegment.stream == stream,
            MediaSegment.sequence == sequence,
        )
    )
    if seg is None:
        raise NotFoundError(f"the visit holds no segment {sequence} of {stream}")
    lo, hi = (
        await db.execute(
            select(func.min(MediaFrame.frame_index), func.max(MediaFrame.frame_index)).where(
                MediaFrame.segment_id == seg.id
            )
        )
    ).one()
    etag = f'"{seg.sha256}"'
    length = int(seg.size_bytes)
    headers = {
        "Accept-Ranges": "bytes",
        "ETag": etag,
        "Repr-Digest": "sha-256=:" + base64.b64encode(bytes.fromhex(seg.sha256)).decode() + ":",
        "Cache-Control": "no-store",
    }
    if lo is not None:
        headers.update({"X-First-Index": str(lo), "X-Last-Index": str(hi)})
    try:
        chosen = select_range(range_, length, etag, if_range)
    except Unsatisfiable:
        await _record(audit, visit, flagged, reason, view="segment", stream=stream,
                      sequence=sequence, range="unsatisfiable")  # fmt: skip
        return Response(status_code=416, headers={**headers, "Content-Range": f"bytes */{length}"})
    try:
        plaintext = await _segment_plaintext(db, ctx.store, ctx.keys.kek, seg.id)
    except IntegrityError as exc:
        raise await _integrity_failure(
            audit, visit, exc, view="segment", stream=stream, sequence=sequence
        ) from exc
    if chosen is None:
        await _record(audit, visit, flagged, reason, view="segment", stream=stream,
                      sequence=sequence, range="all")  # fmt: skip
        return Response(plaintext, media_type="application/octet-stream", headers=headers)
    first, last = chosen
    await _record(audit, visit, flagged, reason, view="segment", stream=stream,
                  sequence=sequence, range=f"{first}-{last}")  # fmt: skip
    return Response(
        plaintext[first : last + 1],
        status_code=206,
        media_type="application/octet-stream",
        headers={**headers, "Content-Range": f"bytes {first}-{last}/{length}"},
    )
