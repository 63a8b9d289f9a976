"""The live relay: every unit a robot sends live, offered to the physicians watching it.

One receive, many sends, no re-encoding: :class:`~file_server.ingest.Ingest` hands each unit
its media sessions deliver (after buffering it for the recorder) to :meth:`Relay.offer`,
which packs the relay header once (:mod:`shared.protocol.live`) and appends the message to
every :class:`Subscription` of that (visit, stream). Offering never blocks and never waits
on a viewer: each subscription's queue is bounded (units and bytes); a viewer whose queue is
full is *skipped*: what waits is dropped, it gets nothing more until the next key unit
(told with a ``skipped`` message), and the robot is asked for one (not again for a viewer
that keeps falling behind: it waits for the regular key units). A joining viewer also
starts at a key unit, and the robot is asked for one then too. Key-unit requests go out
through :meth:`Ingest.push <file_server.ingest.Ingest.push>` (an RTCP PLI on the stream's
session and a ``request`` on the control channel), at most one per stream every
``key_interval_s`` (a later one is deferred, not lost).

The recording never depends on a viewer: the recorder has the unit before the relay sees
it, and nothing here is awaited on the ingest path. Units arrive in frame order; a unit
that is not newer than the stream's last one (a late completion) is not relayed. Units are
held in memory only (nothing of a patient's media reaches a disk here).

The WebSocket side (authentication, access, audit) is :mod:`file_server.api.live`.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
import uuid
from collections import deque
from collections.abc import Awaitable, Callable
from typing import TYPE_CHECKING, Any

from shared.protocol import control as msg
from shared.protocol import live

if TYPE_CHECKING:
    from file_server.recorder import Unit

log = logging.getLogger(__name__)

#: A viewer that falls behind again within this many seconds waits for the robot's regular
#: key units instead of asking for one (a viewer on a link too slow for the stream must not
#: make the robot send key units all the time).
SKIP_KEY_BACKOFF_S = 5.0
#: Sends a request to a visit's robot (``Ingest.push``); whether it was delivered.
Push = Callable[[uuid.UUID, msg.Request], Awaitable[bool]]
StreamKey = tuple[uuid.UUID, str]


class Subscription:
    """One viewer of one stream: a bounded queue of messages, filled by the relay.

    Parameters
    ----------
    relay : Relay
        The relay that fills it.
    visit_id : uuid.UUID
    stream : str
    max_units : int
        Units queued at most before the viewer is skipped to the next key unit.
    max_bytes : int
        Bytes queued at most, likewise.

    Attributes
    ----------
    sent : int
        Units handed out (:meth:`next`).
    dropped : int
        Units this viewer missed by falling behind (not those before its first key unit).
    waited : int
        Units skipped before its first key unit.
    skips : int
        Times it fell behind.
    ended : str or None
        Why the subscription ended (``None`` while it runs).
    """

    def __init__(
        self, relay: Relay, visit_id: uuid.UUID, stream: str, max_units: int, max_bytes: int
    ) -> None:
        self.relay = relay
        self.visit_id = visit_id
        self.stream = stream
        self.max_units = max_units
        self.max_bytes = max_bytes
        self.sent = self.dropped = self.waited = self.skips = 0
        self.ended: str | None = None
        self._queue: deque[bytes | str] = deque()
        self._units = 0
        self._bytes = 0
        self._started = False
        self._waiting_key = True
        self._untold = 0  # units dropped since the viewer was last told
        self._asked_at = -SKIP_KEY_BACKOFF_S  # when its last skip asked for a key unit
        self._wake = asyncio.Event()

    @property
    def queued(self) -> int:
        """Units waiting to be sent."""
        return self._units

    def _clear(self) -> int:
        units = self._units
        self._queue.clear()
        self._units = self._bytes = 0
        return units

    def offer(self, message: bytes, key: bool) -> bool:
        """Queue one packed unit (the relay calls this; never blocks).

        Returns
        -------
        bool
            Whether this viewer now waits for a key unit the robot should be asked for
            (it just fell behind on a unit that is not one, and it did not fall behind
            within :data:`SKIP_KEY_BACKOFF_S` before).
        """
        if self.ended is not None:
            return False
        if self._waiting_key:
            if not key:
                if self._started:
                    self.dropped += 1
                    self._untold += 1
                else:
                    self.waited += 1
                return False
            self._waiting_key = False
        if self._units >= self.max_units or self._bytes + len(message) > self.max_bytes:
            lost = self._clear()
            self.dropped += lost
            self._untold += lost
            self.skips += 1
            self.relay.counts["live_skips"] += 1
            if not key:
                self.dropped += 1
                self._untold += 1
                self._waiting_key = True
                self._wake.set()
                now = time.monotonic()
                if now - self._asked_at < SKIP_KEY_BACKOFF_S:
                    return False
                self._asked_at = now
                return True
        if self._untold:
            self.relay.counts["live_units_dropped"] += self._untold
            self._queue.append(live.text("skipped", dropped=self._untold))
            self._untold = 0
        self._started = True
        self._queue.append(message)
        self._units += 1
        self._bytes += len(message)
        self._wake.set()
        return False

    def end(self, reason: str) -> None:
        """End the subscription: :meth:`next` returns what is queued, then ``None``."""
        if self.ended is None:
            self.ended = reason
            if self._untold:
                self.relay.counts["live_units_dropped"] += self._untold
                self._untold = 0
            self._wake.set()

    async def next(self) -> bytes | str | None:
        """The next message to send: a packed unit (bytes), a text message (str), or
        ``None`` once the subscription has ended and its queue is empty."""
        while not self._queue:
            if self.ended is not None:
                return None
            self._wake.clear()
            await self._wake.wait()
        item = self._queue.popleft()
        if isinstance(item, bytes):
            self._units -= 1
            self._bytes -= len(item)
            self.sent += 1
            self.relay.counts["live_units_relayed"] += 1
        return item


class Relay:
    """The live fan-out of the units being ingested, per (visit, stream).

    Parameters
    ----------
    push : callable
        Sends a :class:`~shared.protocol.control.Request` to a visit's robot
        (:meth:`file_server.ingest.Ingest.push`).
    max_units : int, optional
        Units a viewer's queue holds before it is skipped to the next key unit.
    max_bytes : int, optional
        Bytes a viewer's queue holds, likewise.
    key_interval_s : float, optional
        Key-unit requests per stream at most one this often (later ones are deferred).

    Attributes
    ----------
    counts : dict of str to int
        ``live_subscriptions`` (opened, ever), ``live_units_relayed`` (sent to viewers),
        ``live_units_dropped`` (missed by slow viewers), ``live_skips``,
        ``live_key_requests``, ``live_refused`` and ``live_cut_off`` (by the WebSocket side).
    """

    def __init__(
        self,
        push: Push,
        *,
        max_units: int = 30,
        max_bytes: int = 8 << 20,
        key_interval_s: float = 0.5,
    ) -> None:
        self.push = push
        self.max_units = max_units
        self.max_bytes = max_bytes
        self.key_interval_s = key_interval_s
        self.counts: dict[str, int] = {
            "live_subscriptions": 0,
            "live_units_relayed": 0,
            "live_units_dropped": 0,
            "live_skips": 0,
            "live_key_requests": 0,
            "live_refused": 0,
            "live_cut_off": 0,
        }
        self._subs: dict[StreamKey, set[Subscription]] = {}
        self._last_index: dict[StreamKey, int] = {}
        self._last_request: dict[StreamKey, float] = {}
        self._deferred: dict[StreamKey, asyncio.TimerHandle] = {}
        self._tasks: set[asyncio.Task[Any]] = set()
        self._offer_errors = 0

    # --- viewers -----------------------------------------------------------------------

    def subscribe(self, visit_id: uuid.UUID, stream: str) -> Subscription:
        """A new viewer of ``stream``: it starts at the next key unit (asked for now)."""
        sub = Subscription(self, visit_id, stream, self.max_units, self.max_bytes)
        self._subs.setdefault((visit_id, stream), set()).add(sub)
        self.counts["live_subscriptions"] += 1
        self.request_key(visit_id, stream)
        return sub

    def unsubscribe(self, sub: Subscription) -> None:
        """The viewer went away (idempotent)."""
        sub.end(sub.ended or "unsubscribed")
        key = (sub.visit_id, sub.stream)
        subs = self._subs.get(key)
        if subs is not None:
            subs.discard(sub)
            if not subs:
                del self._subs[key]

    def viewers(self, visit_id: uuid.UUID | None = None) -> int:
        """Open subscriptions (of one visit, or all)."""
        return sum(
            len(subs) for (v, _), subs in self._subs.items() if visit_id is None or v == visit_id
        )

    # --- the ingest's side ---------------------------------------------------------------

    def offer(self, visit_id: uuid.UUID, stream: str, unit: Unit) -> None:
        """One unit received live (called by the ingest on the event loop; no I/O, never
        raises: a fault here is logged once and counted, the recording goes on)."""
        key = (visit_id, stream)
        try:
            last = self._last_index.get(key)
            if last is not None and unit.index <= last:
                return  # a late completion after newer units: a viewer cannot use it
            self._last_index[key] = unit.index
            subs = self._subs.get(key)
            if not subs:
                return
            message = live.pack_header(
                unit.index, unit.key, unit.captured_at.timestamp(), time.time(),
                unit.rtp_timestamp,
            ) + unit.data  # fmt: skip
            behind = False
            for sub in subs:
                behind |= sub.offer(message, unit.key)
            if behind:
                self.request_key(visit_id, stream)
        except Exception:
            self._offer_errors += 1
            if self._offer_errors == 1:
                log.exception("relaying a unit failed (further failures only counted)")

    def end(self, visit_id: uuid.UUID, stream: str, reason: str = "stream-ended") -> None:
        """The stream ended (the robot sent ``stream_end``, or the visit ended): its viewers
        get what is queued, then the end."""
        key = (visit_id, stream)
        self._last_index.pop(key, None)
        handle = self._deferred.pop(key, None)
        if handle is not None:
            handle.cancel()
        for sub in list(self._subs.get(key, ())):
            sub.end(reason)

    # --- key units -----------------------------------------------------------------------

    def request_key(self, visit_id: uuid.UUID, stream: str) -> None:
        """Ask the robot for a key unit of ``stream`` now, or as soon as the rate allows
        (never for ``audio``: every Opus packet is a key unit)."""
        if stream == "audio":
            return
        key = (visit_id, stream)
        if key in self._deferred:
            return  # one is due already
        now = time.monotonic()
        wait = self._last_request.get(key, -1e9) + self.key_interval_s - now
        if wait > 0:
            loop = asyncio.get_running_loop()
            self._deferred[key] = loop.call_later(wait, self._deferred_request, key)
            return
        self._send_request(key, now)

    def _deferred_request(self, key: StreamKey) -> None:
        self._deferred.pop(key, None)
        if self._subs.get(key):
            self._send_request(key, time.monotonic())

    def _send_request(self, key: StreamKey, now: float) -> None:
        visit_id, stream = key
        self._last_request[key] = now
        self.counts["live_key_requests"] += 1
        request = msg.Request(visit_id=str(visit_id), what="key_frame", stream=stream)
        task = asyncio.get_running_loop().create_task(self._push(visit_id, request))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _push(self, visit_id: uuid.UUID, request: msg.Request) -> None:
        try:
            await self.push(visit_id, request)
        except Exception:  # the robot may have gone; the next regular key unit comes anyway
            log.info("key unit request for visit %s not delivered", visit_id)

    # --- life cycle ----------------------------------------------------------------------

    def stats(self) -> dict[str, int]:
        """The counts, and ``live_viewers`` (open subscriptions now); no ids, no PHI."""
        return {**self.counts, "live_viewers": self.viewers()}

    async def aclose(self) -> None:
        """End every subscription (the server stops) and the pending requests."""
        for subs in list(self._subs.values()):
            for sub in list(subs):
                sub.end("server-stopping")
        for handle in self._deferred.values():
            handle.cancel()
        self._deferred.clear()
        tasks, self._tasks = set(self._tasks), set()
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
