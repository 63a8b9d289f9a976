"""Units a robot uploads from its spool (what did not arrive live), stored once.

``POST /ingest/visits/{visit_id}/streams/{stream}/units``, robots only, the visit opened by
this robot on the control channel; the body is :mod:`shared.protocol.upload`'s framing. The
answer, once every new unit is durable: ``{"stored": [[first, last], ...], "duplicates": N,
"conflicts": [...], "refused": [...]}``.
"""

from __future__ import annotations

import uuid
from typing import Annotated, Any

from fastapi import APIRouter, Path, Request

from file_server.context import ServerContext
from file_server.ingest import IngestRefused
from shared.api.problems import problem_responses
from shared.errors import AccessDenied, ConflictError, NotFoundError, RecordError
from shared.protocol.errors import MalformedPacket
from shared.protocol.upload import parse_units
from shared.security.tokens import Claims

router = APIRouter(prefix="/ingest", tags=["ingest"])

#: Largest upload body, bytes (the robot sends batches well below it).
MAX_UPLOAD = 64 << 20
Stream = Annotated[str, Path(pattern=r"^(camera-[1-4]|audio|sensors)$")]


class PayloadTooLarge(RecordError):
    status = 413
    title = "Payload too large"
    slug = "too-large"


async def read_body(request: Request, limit: int, what: str) -> bytes:
    """The request's body, refused with 413 (``"{what} holds at most {limit} bytes"``) as
    soon as its declared or its read length passes ``limit`` bytes."""
    length = request.headers.get("content-length")
    if length is not None and length.isdigit() and int(length) > limit:
        raise PayloadTooLarge(f"{what} holds at most {limit} bytes")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > limit:
            raise PayloadTooLarge(f"{what} holds at most {limit} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


@router.post(
    "/visits/{visit_id}/streams/{stream}/units",
    responses=problem_responses(403, 404, 409, 413, 507),
)
async def upload_units(visit_id: uuid.UUID, stream: Stream, request: Request) -> dict[str, Any]:
    """Store units from the robot's spool (idempotent: a unit held already is not doubled).

    The robot was found enrolled and active when it opened the visit on its control
    channel; the token's subject must be that robot. No database session is held while the
    units are made durable (the recorder needs one of its own).
    """
    claims: Claims | None = getattr(request.state, "claims", None)
    if claims is None or claims.subject_kind != "robot":
        raise AccessDenied("only the visit's robot uploads its units")
    ctx: ServerContext = request.app.state.ctx
    state = ctx.ingest.visits.get(visit_id)
    if state is None or state.robot_id != claims.subject_id:
        raise NotFoundError("no visit open on the control channel with this id")
    try:
        units = parse_units(await read_body(request, MAX_UPLOAD, "an upload"))
    except MalformedPacket as exc:
        raise RecordError(f"upload refused: {exc}") from None
    try:
        result = await ctx.ingest.upload(state, stream, units)
    except IngestRefused as exc:
        raise InsufficientStorage(exc.detail, code=exc.code) from None
    if result["conflicts"]:
        raise ConflictError(
            "units with these indices are stored with other bytes", indices=result["conflicts"]
        )
    if result["stored"]:
        await ctx.completion.check(visit_id)
    return result


class InsufficientStorage(RecordError):
    status = 507
    title = "Insufficient storage"
    slug = "storage-full"
