"""What the viewer holds of a visit's media: decoded frames in memory, and manifests in the
compact form the page reads.

Nothing here touches the disk: frames fetched from the file server are kept as the PNG
bytes it sent, in a least-recently-used cache bounded in bytes (:class:`FrameCache`), and
are gone when the viewer stops. Concurrent requests for the same frame share one fetch.
"""

from __future__ import annotations

import asyncio
from collections import OrderedDict
from collections.abc import Awaitable, Callable, Hashable
from dataclasses import dataclass
from datetime import datetime
from typing import Any

#: Default bound of the frame cache, bytes.
DEFAULT_CACHE_BYTES = 256 << 20


@dataclass(frozen=True)
class CachedFrame:
    """One frame (or mask) as the file server sent it.

    Attributes
    ----------
    data : bytes
        The PNG.
    exact : bool
        Whether the frame carries an exactly coded ROI.
    captured_at : str or None
        Capture time (ISO-8601, server clock).
    """

    data: bytes
    exact: bool
    captured_at: str | None


class FrameCache:
    """A byte-bounded LRU of frames, with one fetch per key at a time.

    Parameters
    ----------
    max_bytes : int, optional
        The most bytes held; the least recently used frames go first.
    max_fetches : int, optional
        Fetches from the hospital at once (a playing slider asks for many).
    """

    def __init__(self, max_bytes: int = DEFAULT_CACHE_BYTES, max_fetches: int = 4) -> None:
        self.max_bytes = max_bytes
        self._items: OrderedDict[Hashable, CachedFrame] = OrderedDict()
        self._bytes = 0
        self._pending: dict[Hashable, asyncio.Future[CachedFrame]] = {}
        self._fetches = asyncio.Semaphore(max_fetches)

    @property
    def bytes(self) -> int:
        """Bytes held now."""
        return self._bytes

    def __len__(self) -> int:
        return len(self._items)

    def _put(self, key: Hashable, frame: CachedFrame) -> None:
        size = len(frame.data)
        if size > self.max_bytes:
            return
        old = self._items.pop(key, None)
        if old is not None:
            self._bytes -= len(old.data)
        self._items[key] = frame
        self._bytes += size
        while self._bytes > self.max_bytes:
            _, gone = self._items.popitem(last=False)
            self._bytes -= len(gone.data)

    async def get(self, key: Hashable, fetch: Callable[[], Awaitable[CachedFrame]]) -> CachedFrame:
        """The frame under ``key``, fetched with ``fetch`` when not held (errors of the fetch
        are raised to every waiter and nothing is cached)."""
        found = self._items.get(key)
        if found is not None:
            self._items.move_to_end(key)
            return found
        pending = self._pending.get(key)
        if pending is not None:
            return await asyncio.shield(pending)
        future: asyncio.Future[CachedFrame] = asyncio.get_running_loop().create_future()
        self._pending[key] = future
        try:
            async with self._fetches:
                frame = await fetch()
        except BaseException as exc:
            future.set_exception(exc)
            future.exception()  # retrieved: no "never retrieved" warning without waiters
            raise
        finally:
            self._pending.pop(key, None)
        future.set_result(frame)
        self._put(key, frame)
        return frame

    def clear(self) -> None:
        """Forget every frame."""
        self._items.clear()
        self._bytes = 0


def _seconds(text: str) -> float:
    return datetime.fromisoformat(text.replace("Z", "+00:00")).timestamp()


def compact_manifest(manifest: dict[str, Any]) -> dict[str, Any]:
    """The manifest as the page reads it: per camera stream, parallel arrays.

    Parameters
    ----------
    manifest : dict
        ``{"visit", "streams": [{"stream", "frames": [{"index", "captured_at", "key",
        "sha256"}]}]}`` (the file server's).

    Returns
    -------
    dict
        ``{"visit", "started_at": Unix seconds or null, "streams": {"camera-N": {"index":
        [...], "t": [seconds since the visit's first frame], "key": [bool, ...]}}}``, frames
        in index order; streams other than cameras are left out.
    """
    streams: dict[str, dict[str, list[Any]]] = {}
    times: dict[str, list[tuple[int, float, bool]]] = {}
    for s in manifest.get("streams") or []:
        name = str(s.get("stream"))
        if not name.startswith("camera-"):
            continue
        rows = sorted(
            (int(f["index"]), _seconds(str(f["captured_at"])), bool(f.get("key")))
            for f in s.get("frames") or []
        )
        times[name] = rows
    start = min((rows[0][1] for rows in times.values() if rows), default=None)
    for name, rows in sorted(times.items()):
        streams[name] = {
            "index": [r[0] for r in rows],
            "t": [round(r[1] - (start or 0.0), 4) for r in rows],
            "key": [r[2] for r in rows],
        }
    return {"visit": manifest.get("visit"), "started_at": start, "streams": streams}
