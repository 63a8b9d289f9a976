"""A visit's manifest: what the server holds, per stream (ARCHITECTURE's contract format)."""

from __future__ import annotations

import uuid
from typing import Any

from sqlalchemy import select
from sqlalchemy.ext.asyncio import AsyncSession

from shared.db import Encounter, MediaFrame
from shared.errors import NotFoundError

#: Streams in the order a manifest lists them.
STREAM_ORDER = ("camera-1", "camera-2", "camera-3", "camera-4", "audio", "sensors")


def iso(moment: Any) -> str:
    """ISO-8601 UTC with a ``Z``."""
    return str(moment.isoformat().replace("+00:00", "Z"))


async def visit_manifest(db: AsyncSession, visit_id: uuid.UUID) -> dict[str, Any]:
    """``{"visit": ID, "streams": [{"stream", "frames": [{"index", "captured_at", "key",
    "sha256"}]}]}``, frames by index; raises :class:`NotFoundError` for an unknown visit."""
    if await db.get(Encounter, visit_id) is None:
        raise NotFoundError(f"no visit {visit_id}")
    rows = await db.execute(
        select(
            MediaFrame.stream,
            MediaFrame.frame_index,
            MediaFrame.captured_at,
            MediaFrame.is_keyframe,
            MediaFrame.sha256,
        )
        .where(MediaFrame.encounter_id == visit_id)
        .order_by(MediaFrame.stream, MediaFrame.frame_index)
    )
    streams: dict[str, list[dict[str, Any]]] = {}
    for stream, index, captured, key, sha in rows:
        streams.setdefault(stream, []).append(
            {"index": index, "captured_at": iso(captured), "key": bool(key), "sha256": sha}
        )
    order = {s: i for i, s in enumerate(STREAM_ORDER)}
    return {
        "visit": str(visit_id),
        "streams": [
            {"stream": s, "frames": streams[s]}
            for s in sorted(streams, key=lambda s: (order.get(s, 99), s))
        ],
    }
