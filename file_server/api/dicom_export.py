"""A visit's frame exported as DICOM: ``GET /visits/{id}/streams/{s}/frames/{k}.dcm``; its
camera stream as DICOM video: ``GET /visits/{id}/streams/{s}/export.dcm[?from=&to=]``.

The decoded frame of ``GET /visits/{id}/streams/{s}/frames/{k}`` (the same picture as its
PNG, RGB) as a VL Photographic Image object (:func:`file_server.dicom.vl_photographic`):
the patient's name, MRN, birth date and sex from the records, the study from the visit (its
start; the visit's physician as referring physician), one series per camera, the frame's
capture time as acquisition and content time. UIDs derive from the visit, camera and index,
so a frame exported twice is the same SOP instance.

**Plaintext by design**, as ``export.mp4``: one audit entry per export (``view: "export"``,
``format: "dicom"``, the stream and index) with the patient's id and the break-glass flag.
Access as every records route (:func:`file_server.api.records._visible`).

The video is a Video Photographic Image in the H.264 High Profile / Level 4.1 transfer
syntax, streamed as ``export.mp4`` is (one segment object at a time, decoded and encoded
with libx264 in a worker thread, a pixel data fragment per segment; the header, which
names the frame count, goes out once the first picture decoded): one frame per index from
the first key unit, a dropped index or an undecodable unit repeating the previous picture.
Audited before the first byte (``format: "dicom-video"``); no key unit is 409.

The router is included before the records router: ``frames/{k}.dcm`` would otherwise match
``frames/{k}`` and fail its integer validation.
"""

from __future__ import annotations

import asyncio
import hashlib
import logging
import uuid
from collections.abc import AsyncIterator
from dataclasses import replace
from datetime import datetime
from fractions import Fraction
from typing import Annotated

import av
import numpy as np
from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import StreamingResponse
from numpy.typing import NDArray
from sqlalchemy import select

from file_server.api.downloads import MAX_INDEX, _Row, _segment, decodable_rows
from file_server.api.records import (
    Camera,
    Index,
    VisitId,
    _ctx,
    _decoded,
    _record,
    _visible,
)
from file_server.dicom import (
    DICOM_MEDIA_TYPE,
    VIDEO_TRAILER,
    StillSource,
    VideoSource,
    video_fragment,
    video_header,
    vl_photographic,
)
from file_server.storage.base import BlobStore, IntegrityError
from shared.api.deps import AuditDep, ClinicianDep, DbDep
from shared.api.problems import problem_responses
from shared.codec.composite import CompositeDecoder, planes_image
from shared.codec.frames import FrameNotDecodable
from shared.codec.lossless import CodecError
from shared.codec.lossy import MissingReference, Planes
from shared.codec.x264 import planes_to_frame
from shared.db import AdministrativeGender, Encounter, MediaFrame, Patient, User

log = logging.getLogger(__name__)

router = APIRouter(tags=["records"], responses=problem_responses(401, 403, 404, 422))

_SEX = {
    AdministrativeGender.male: "M",
    AdministrativeGender.female: "F",
    AdministrativeGender.other: "O",
}


def _pn(*parts: str) -> str:
    """A DICOM person name: components joined by ``^``, each at most 64 characters."""
    return "^".join(p.replace("^", " ").replace("\\", " ")[:64] for p in parts)


async def _source(
    db: DbDep, visit: Encounter, stream: str, index: int, rgb: NDArray[np.uint8], exact: bool,
    captured_at: datetime, unit_bytes: int | None,
) -> StillSource:  # fmt: skip
    """The records a frame (or a stream starting at frame ``index``) is filed under."""
    patient = await db.get(Patient, visit.patient_id)
    physician = await db.get(User, visit.practitioner_id)
    assert patient is not None  # a visit's patient is a foreign key
    rows, cols = rgb.shape[:2]
    return StillSource(
        rgb=rgb,
        exact_everywhere=exact,
        compression_ratio=rows * cols * 1.5 / max(1, unit_bytes or 1),
        patient_name=_pn(patient.family_name, patient.given_name),
        mrn=patient.identifier,
        birth_date=patient.birth_date,
        sex=_SEX.get(patient.gender, ""),
        visit_id=visit.id,
        visit_start=visit.period_start,
        practitioner=_physician(physician.display_name) if physician is not None else "",
        stream=stream,
        index=index,
        captured_at=captured_at,
    )


def _physician(display_name: str) -> str:
    """``Family^Given`` of a display name (its last word the family name)."""
    given, _, family = display_name.strip().rpartition(" ")
    return _pn(family, given) if given else _pn(family, "")


@router.get(
    "/visits/{visit_id}/streams/{stream}/frames/{index}.dcm",
    response_class=Response,
    responses={
        200: {"content": {DICOM_MEDIA_TYPE: {}}, "description": "the frame as DICOM"},
        **problem_responses(409, 500),
    },
)
async def export_frame_dicom(
    request: Request,
    visit_id: VisitId,
    stream: Camera,
    index: Index,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
) -> Response:
    """The decoded frame as a DICOM VL Photographic Image (``application/dicom``), filed
    under the patient and the visit; a plaintext export, audited."""
    visit, flagged, reason, frame = await _decoded(
        request, db, principal, audit, visit_id, stream, index, "export"
    )
    unit_bytes = await db.scalar(
        select(MediaFrame.size_bytes).where(
            MediaFrame.encounter_id == visit.id,
            MediaFrame.stream == stream,
            MediaFrame.frame_index == index,
        )
    )
    rgb = planes_image(frame.planes, rgb=True)
    src = await _source(db, visit, stream, index, rgb, bool(frame.mask.all()),
                        frame.captured_at, unit_bytes)  # fmt: skip
    body = await asyncio.to_thread(vl_photographic, src)
    await _record(audit, visit, flagged, reason, view="export", format="dicom", stream=stream,
                  index=index)  # fmt: skip
    camera = stream.rsplit("-", 1)[1]
    return Response(
        body,
        media_type=DICOM_MEDIA_TYPE,
        headers={
            "Content-Disposition": (
                f'attachment; filename="visit-{visit.id}-camera-{camera}-frame-{index}.dcm"'
            ),
            "Cache-Control": "no-store",
            "X-Roi-Exact": "true" if frame.exact else "false",
        },
    )


class _AnnexB:
    """Composite units in, H.264 (High, level 4.1, Annex B) out, one picture per index.

    A missing index (a frame the robot dropped) and a unit that does not decode repeat the
    previous picture, so the video keeps one frame per index at the stream's rate (what
    ``NumberOfFrames`` and ``FrameTime``, written before the first fragment, promise).
    """

    def __init__(self, rate: Fraction) -> None:
        self.rate = rate
        self.decoder = CompositeDecoder()
        self.codec: av.VideoCodecContext | None = None
        self.last: Planes | None = None
        self.next_index: int | None = None
        self.frames = 0
        self.repeated = 0

    def _open(self, planes: Planes) -> av.VideoCodecContext:
        h, w = planes[0].shape
        codec = av.CodecContext.create("libx264", "w")
        assert isinstance(codec, av.VideoCodecContext)
        codec.width, codec.height, codec.pix_fmt = w, h, "yuv420p"
        codec.time_base, codec.framerate = 1 / self.rate, self.rate
        codec.options = {"crf": "18", "preset": "veryfast", "profile": "high", "level": "4.1",
                         "g": str(max(1, round(2 * float(self.rate))))}  # fmt: skip
        self.codec = codec
        return codec

    def _encode(self, planes: Planes) -> bytes:
        codec = self.codec or self._open(planes)
        frame = planes_to_frame(planes)
        frame.pts = self.frames
        self.frames += 1
        return b"".join(bytes(p) for p in codec.encode(frame))

    def size(self) -> tuple[int, int] | None:
        """(rows, columns) once a picture decoded."""
        return None if self.last is None else self.last[0].shape

    def add(self, index: int, unit: bytes) -> bytes:
        """Decode the unit of ``index`` and encode it (after any missing indices)."""
        out = b""
        try:
            planes: Planes | None = self.decoder.decode(unit).planes
        except (CodecError, MissingReference):
            planes = None
        if planes is not None and self.last is not None and planes[0].shape != self.last[0].shape:
            planes = None  # a stream does not change size
        if self.next_index is not None and self.last is not None:
            for _ in range(self.next_index, index):
                out += self._encode(self.last)
                self.repeated += 1
        if planes is None:
            if self.last is None:
                raise FrameNotDecodable("the stream's first key unit does not decode")
            planes = self.last
            self.repeated += 1
        out += self._encode(planes)
        self.last, self.next_index = planes, index + 1
        return out

    def close(self) -> bytes:
        """Flush the encoder: the last bytes."""
        if self.codec is None:
            return b""
        return b"".join(bytes(p) for p in self.codec.encode(None))


def _encode_units(enc: _AnnexB, units: list[tuple[int, bytes]], last: bool) -> bytes:
    data = b"".join(enc.add(index, unit) for index, unit in units)
    return data + enc.close() if last else data


async def _video_body(
    store: BlobStore, kek: bytes, visit_id: uuid.UUID, stream: str, rows: list[_Row],
    rate: Fraction, template: StillSource, frames: int, unit_bytes: float,
) -> AsyncIterator[bytes]:  # fmt: skip
    enc = _AnnexB(rate)
    pos, started = 0, False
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
            data = await asyncio.to_thread(_encode_units, enc, units, pos >= len(rows))
            if not started:
                shape = enc.size()
                assert shape is not None  # the first unit decoded, or add() raised
                ratio = shape[0] * shape[1] * 1.5 / max(1.0, unit_bytes)
                src = replace(template, rgb=np.zeros((*shape, 3), np.uint8),
                              compression_ratio=ratio)  # fmt: skip
                frame_ms = 1000 / float(rate)
                yield await asyncio.to_thread(video_header, VideoSource(src, frames, frame_ms))
                started = True
            if data:
                yield video_fragment(data)
        yield VIDEO_TRAILER
    except (IntegrityError, FrameNotDecodable) as exc:
        log.error("DICOM video export of visit %s %s broken off: %s", visit_id, stream, exc)
        raise
    log.info("exported visit %s %s as DICOM video: %d frames (%d repeated)", visit_id, stream,
             enc.frames, enc.repeated)  # fmt: skip


@router.get(
    "/visits/{visit_id}/streams/{stream}/export.dcm",
    response_class=StreamingResponse,
    responses={
        200: {"content": {DICOM_MEDIA_TYPE: {}}, "description": "the stream as DICOM video"},
        **problem_responses(409),
    },
)
async def export_video_dicom(
    request: Request,
    visit_id: VisitId,
    stream: Camera,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
    first: Annotated[int, Query(alias="from", ge=0, le=MAX_INDEX)] = 0,
    last: Annotated[int, Query(alias="to", ge=0, le=MAX_INDEX)] = MAX_INDEX,
) -> StreamingResponse:
    """The camera stream (frames ``from`` .. ``to``) as a DICOM Video Photographic Image
    (H.264 High Profile / Level 4.1 transfer syntax), streamed; a plaintext export,
    audited."""
    ctx = _ctx(request)
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    rows, rate = await decodable_rows(db, visit.id, stream, first, last)
    frames = rows[-1][0] - rows[0][0] + 1
    unit_bytes = sum(r[4] for r in rows) / len(rows)
    template = await _source(db, visit, stream, rows[0][0], np.zeros((1, 1, 3), np.uint8),
                             False, rows[0][2], None)  # fmt: skip
    await _record(audit, visit, flagged, reason, view="export", format="dicom-video",
                  stream=stream, units=len(rows), first=rows[0][0], last=rows[-1][0])  # fmt: skip
    camera = stream.rsplit("-", 1)[1]
    return StreamingResponse(
        _video_body(
            ctx.store, ctx.keys.kek, visit.id, stream, rows, rate, template, frames, unit_bytes
        ),  # fmt: skip
        media_type=DICOM_MEDIA_TYPE,
        headers={
            "Content-Disposition": f'attachment; filename="visit-{visit.id}-camera-{camera}.dcm"',
            "Cache-Control": "no-store",
            "X-Frames": str(frames),
        },
    )
