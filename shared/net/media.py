"""The asyncio media endpoints of a service: one camera's (or the audio's) RTP session.

:class:`MediaSender` (the robot) and :class:`MediaReceiver` (the file server) are thin shells
around the sans-IO :class:`~shared.protocol.session.SenderSession` and
:class:`~shared.protocol.session.ReceiverSession`: they own the session's two UDP sockets
(RTP on an even port P, RTCP on P+1) and its timers, and read the clock (``time.time()``,
Unix seconds, so that RTCP's NTP timestamps mean wall-clock time).

Symmetric RTP: each side sends from the sockets it receives on, and the receiver answers to
the addresses the sender's authenticated packets came from, so NAT boxes and relays in the
middle work, and so does a robot that changes access point.

One port pair per session: many sessions share one process and one event loop, each with
its own sockets (``docs/transport.md``, "Endpoints").

Example
-------
>>> async def robot(frames):  # doctest: +SKIP
...     async with MediaSender(("server", 40000), device_key, salt=salt) as tx:
...         for index, (au, key, t) in enumerate(frames):
...             tx.send(au, key or tx.key_frame_requested, t, index)
...         await tx.aclose(drain=1.0)
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import Callable
from types import TracebackType
from typing import Any

from shared.net.udp import Address, DatagramSocket, open_pair, open_socket
from shared.protocol.session import (
    BUSY_POLL_S,
    FrameCallback,
    ReceivedFrame,
    ReceiverConfig,
    ReceiverSession,
    SenderConfig,
    SenderSession,
)

__all__ = ["Address", "FrameCallback", "MediaReceiver", "MediaSender", "ReceivedFrame"]

log = logging.getLogger(__name__)

#: Sender reports: every 50 ms for the first half second (feedback finds its path through
#: NATs and relays), then every 500 ms, every 250 ms while draining.
SR_FAST, SR_FAST_FOR, SR_INTERVAL, SR_DRAIN = 0.05, 0.5, 0.5, 0.25
#: BYE goes out this many times, this many seconds apart (it may be lost too).
BYE_REPEATS, BYE_GAP = 3, 0.02


def _end_nap(nap: asyncio.Future[None]) -> None:
    if not nap.done():
        nap.set_result(None)


def _any_host(to: Address) -> str:
    return "::" if ":" in to[0] else "0.0.0.0"  # noqa: S104 (any local address)


class MediaSender:
    """The sending end of one session (the robot's camera).

    Parameters
    ----------
    to : (str, int)
        The receiver's RTP address; RTCP goes to its port + 1.
    device_key : bytes
        The robot's 32-byte device key.
    config : SenderConfig, optional
    salt : bytes, optional
        The session's 8-byte salt (the server chose it); fresh random when omitted.
    bind_host : str, optional
        Local address of the two sockets (any address of ``to``'s family by default;
        the ports are ephemeral).
    on_key_request : callable, optional
        Called (no arguments) when the receiver asks for a key frame (PLI/FIR) and none is
        pending yet; an exception from it is logged once and counted.

    Notes
    -----
    Use ``async with MediaSender(...) as tx`` or :meth:`start` / :meth:`aclose`. Leaving
    the ``async with`` block closes with the default drain, or with none on an exception.
    """

    def __init__(
        self,
        to: Address,
        device_key: bytes,
        config: SenderConfig | None = None,
        *,
        salt: bytes | None = None,
        bind_host: str | None = None,
        on_key_request: Callable[[], None] | None = None,
    ) -> None:
        if salt is not None and len(salt) != 8:
            raise ValueError(f"a session salt is 8 bytes, this one {len(salt)}")
        self.config = config or SenderConfig()
        self.session = SenderSession(device_key, self.config, time.time(), salt=salt)
        self.on_key_request = on_key_request
        self._to = to
        self._bind_host = bind_host or _any_host(to)
        self._rtp: DatagramSocket | None = None
        self._rtcp: DatagramSocket | None = None
        self._timer: asyncio.Task[None] | None = None
        self._started = 0.0
        self._state = "new"  # new -> open -> closing -> closed
        self._closed = asyncio.Event()
        self._callback_errors = 0
        self._after_close = 0

    # --- life cycle -------------------------------------------------------------------

    async def start(self) -> None:
        """Open the two sockets, send the first sender report at once (the feedback path
        through NATs and relays) and start the report timer."""
        if self._state != "new":
            raise RuntimeError(f"MediaSender.start() on a {self._state} sender")
        host = self._bind_host
        self._rtp = await open_socket((host, 0), lambda data, addr: None)
        try:
            self._rtcp = await open_socket((host, 0), self._on_feedback)
        except OSError:
            self._rtp.close()
            raise
        self._state = "open"
        self._started = time.time()
        self._send_report()
        self._timer = asyncio.create_task(self._reports(), name=f"sender-reports-{self._to}")

    async def __aenter__(self) -> MediaSender:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose(0.0 if exc_type is not None else 1.0)

    async def aclose(self, drain: float = 1.0) -> None:
        """End the session: keep answering NACKs for ``drain`` seconds, send BYE (three
        times, 20 ms apart), close the sockets.

        Never hangs (it sleeps ``drain`` + 0.04 s at most) and is idempotent: a second call
        waits for the first to finish. Cancelling it still closes the sockets.
        """
        if self._state == "new":
            self._state = "closed"
            self._closed.set()
            return
        if self._state != "open":
            await self._closed.wait()
            return
        self._state = "closing"
        try:
            if drain > 0:
                await asyncio.sleep(drain)
            self._stop_timer()
            for i in range(BYE_REPEATS):
                self._send_rtcp(self.session.bye())
                if i + 1 < BYE_REPEATS:
                    await asyncio.sleep(BYE_GAP)
        finally:
            self._stop_timer()
            for sock in (self._rtp, self._rtcp):
                if sock is not None:
                    sock.close()
            self._state = "closed"
            self._closed.set()

    def _stop_timer(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            self._timer = None

    # --- media ------------------------------------------------------------------------

    def send(self, au: bytes, key: bool, capture_time: float, index: int) -> None:
        """Send one access unit now: packetise, add FEC, protect, hand to the socket.

        Non-blocking (the datagrams are queued in the kernel or the transport).

        Parameters
        ----------
        au : bytes
            The access unit (at most 4095 fragments, about 4.6 MB at the default MTU).
        key : bool
            A decoder refresh point (clears :attr:`key_frame_requested`).
        capture_time : float
            Unix seconds on this machine's clock at which the frame was captured: its RTP
            timestamp (the receiver maps it back through the sender reports).
        index : int
            The source frame index (``>= 0``); the payload carries ``index & 0xFFFF``.

        Raises
        ------
        RuntimeError
            Before :meth:`start`. Once :meth:`aclose` has begun, a frame is dropped and
            counted (``frames_after_close``): a race at shutdown, not an error.
        """
        if self._state != "open" or self._rtp is None:
            if self._state == "new":
                raise RuntimeError("MediaSender.send() before start()")
            self._after_close += 1
            return
        if index < 0:
            raise ValueError(f"frame index must be >= 0, got {index}")
        if not self.session.anchored:  # an Opus session's clock starts at its first frame:
            self.session.anchor(index, capture_time)  # say so (an SR) before the frame
            self._send_report()
        datagrams = self.session.send_frame(
            au, key, time.time(), frame=index, capture_time=capture_time
        )
        for datagram in datagrams:
            self._rtp.send(datagram, self._to)

    @property
    def key_frame_requested(self) -> bool:
        """Whether the receiver asked for a key frame that has not been sent yet."""
        return self.session.key_frame_requested

    @property
    def to(self) -> Address:
        """The receiver's RTP address."""
        return self._to

    def retarget(self, to: Address) -> None:
        """Send to a new receiver address from now on (the server moved the session to
        another port); a sender report goes there at once."""
        self._to = to
        if self._state in ("open", "closing"):
            self._send_report()

    def stats(self) -> dict[str, Any]:
        """The session's counts (``frames_sent``, ``packets_sent``, ``fec_packets``,
        ``rtx_packets``, ``rtt_ms`` ...) plus ``frames_after_close`` and
        ``callback_errors``."""
        return {
            **self.session.stats(),
            "frames_after_close": self._after_close,
            "callback_errors": self._callback_errors,
        }

    # --- RTCP -------------------------------------------------------------------------

    def _send_rtcp(self, data: bytes) -> None:
        if self._rtcp is not None:
            self._rtcp.send(data, (self._to[0], self._to[1] + 1))

    def _send_report(self) -> None:
        self._send_rtcp(self.session.report(time.time()))

    async def _reports(self) -> None:
        while True:
            if self._state == "closing":
                interval = SR_DRAIN
            elif time.time() - self._started < SR_FAST_FOR:
                interval = SR_FAST
            else:
                interval = SR_INTERVAL
            await asyncio.sleep(interval)
            self._send_report()

    def _on_feedback(self, data: bytes, addr: Any) -> None:
        pending = self.session.key_frame_requested
        rtx = self.session.on_rtcp(data, time.time())
        if self._rtp is not None:
            for datagram in rtx:
                self._rtp.send(datagram, self._to)
        if self.session.key_frame_requested and not pending and self.on_key_request:
            try:
                self.on_key_request()
            except Exception:
                self._callback_errors += 1
                if self._callback_errors == 1:
                    log.exception("on_key_request failed (further failures only counted)")


class MediaReceiver:
    """The receiving end of one session (the file server's ingest of one stream).

    Parameters
    ----------
    listen : (str, int)
        Local RTP address; RTCP binds its port + 1. Port 0 picks a free even pair
        (:attr:`ports` tells which).
    device_key : bytes
        The enrolled robot's device key.
    consumer : callable
        Called with each :class:`ReceivedFrame` that completes, on time or late, exactly
        once, in frame order (a frame completed after it was given up, a rare case, comes
        when it completes, flagged late). Frames that never complete are counted lost.
        It runs on the event loop: it should only enqueue. An exception from it is logged
        once and counted (``consumer_errors``); the session carries on.
    config : ReceiverConfig, optional
    salt : bytes, optional
        The announced 8-byte session salt: only packets of it are accepted (others are
        counted as ``dropped["unexpected-salt"]`` and never move the peer address).
        Without it a new authenticated salt replaces the stream (a reconnect).
    first_index : int
        The stream's first frame index (16-bit frame numbers extend around it).

    Attributes
    ----------
    ended : asyncio.Event
        Set at the sender's BYE (and at :meth:`aclose`, so a waiter never hangs).
    """

    def __init__(
        self,
        listen: Address,
        device_key: bytes,
        consumer: FrameCallback,
        config: ReceiverConfig | None = None,
        *,
        salt: bytes | None = None,
        first_index: int = 0,
    ) -> None:
        self.config = config or ReceiverConfig()
        self.session = ReceiverSession(
            device_key,
            self.config,
            time.time(),
            salt=salt,
            first_index=first_index,
            on_frame=consumer,
        )
        self.ended = asyncio.Event()
        self._listen = listen
        self._rtp: DatagramSocket | None = None
        self._rtcp: DatagramSocket | None = None
        self._task: asyncio.Task[None] | None = None
        self._state = "new"
        self._poll_errors = 0
        self._poll_soon = False
        self._nap: asyncio.Future[None] | None = None  # the poll timer's sleep
        self._nap_until = 0.0

    # --- life cycle -------------------------------------------------------------------

    async def start(self) -> None:
        """Bind RTP on ``listen`` and RTCP on its port + 1; start the poll timer (NACK,
        PLI, RR, frame release).

        Raises
        ------
        OSError
            A port is taken.
        """
        if self._state != "new":
            raise RuntimeError(f"MediaReceiver.start() on a {self._state} receiver")
        self._rtp, self._rtcp = await open_pair(self._listen, self._on_rtp, self._on_rtcp)
        self._state = "open"
        self._task = asyncio.create_task(self._polls(), name=f"receiver-polls-{self.ports[0]}")

    async def __aenter__(self) -> MediaReceiver:
        await self.start()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.aclose()

    async def aclose(self) -> None:
        """Stop: flush the jitter buffer (frames complete but not yet handed out go to the
        consumer, the incomplete ones count lost), close the sockets, set :attr:`ended`.
        Idempotent; never waits on the network."""
        if self._state == "closed":
            return
        was_open = self._state == "open"
        self._state = "closed"
        task, self._task = self._task, None
        try:
            if task is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
        finally:
            if was_open:
                self.session.finish(time.time())
            for sock in (self._rtp, self._rtcp):
                if sock is not None:
                    sock.close()
            self.ended.set()

    # --- the session ------------------------------------------------------------------

    @property
    def ports(self) -> tuple[int, int]:
        """The bound (RTP, RTCP) ports."""
        if self._rtp is None or self._rtcp is None:
            raise RuntimeError("MediaReceiver not started")
        return self._rtp.port, self._rtcp.port

    @property
    def bye(self) -> bool:
        """Whether the sender said BYE."""
        return self.session.bye

    @property
    def peer(self) -> Any:
        """The sender's RTP address (from its authenticated packets; ``None`` before)."""
        return self.session.peer_rtp

    def request_key_frame(self) -> None:
        """Send a PLI now (a physician asked for a key frame); a no-op before the
        sender's path is known."""
        if self._state == "open" and self._rtcp is not None:
            for datagram in self.session.key_frame_request(time.time()):
                self._rtcp.send(datagram, self.session.peer_rtcp)

    def stats(self) -> dict[str, Any]:
        """The session's counts so far (final after :meth:`aclose`): ``frames_complete``,
        ``frames_late``, ``frames_lost``, ``packets_lost_before_repair`` ... plus
        ``frames_delivered``, ``frames_skipped`` (index gaps at the source),
        ``consumer_errors`` and ``bye``."""
        return {**self.session.stats(), **self.session.delivery(), "bye": self.bye}

    def _on_rtp(self, data: bytes, addr: Any) -> None:
        now = time.time()
        self.session.on_rtp(data, addr, now)
        if self.session.frame_completed and not self._poll_soon:
            # hand the frame out now, not at the next timer tick; after the datagrams
            # already read in this loop iteration (a sender report among them)
            self._poll_soon = True
            asyncio.get_running_loop().call_soon(self._poll_now)
        nap = self._nap
        if nap is not None and self._nap_until > now + BUSY_POLL_S and self.session.busy:
            # idle, the poll timer sleeps until the next report: this packet opened a frame
            # (or revealed a gap), so polls every BUSY_POLL_S again from now
            self._nap = None
            if not nap.done():
                nap.set_result(None)

    def _poll_now(self) -> None:
        self._poll_soon = False
        if self._state == "open":
            self._poll(time.time())

    def _poll(self, now: float) -> None:
        try:
            if self._rtcp is not None:
                for datagram in self.session.poll(now):
                    self._rtcp.send(datagram, self.session.peer_rtcp)
        except Exception:  # a bug must not stop the session: count it, say it once
            self._poll_errors += 1
            if self._poll_errors == 1:
                log.exception("receiver poll failed (further failures only counted)")

    def _on_rtcp(self, data: bytes, addr: Any) -> None:
        self.session.on_rtcp(data, addr, time.time())
        if self.session.bye:
            self.ended.set()

    async def _polls(self) -> None:
        """Poll at the session's next wake-up: every :data:`BUSY_POLL_S` while frames are
        open, else at its next receiver report; a packet that makes an idle session busy
        ends the nap (:meth:`_on_rtp`). Idle streams then cost no 200 wake-ups a second
        (twenty of them took ~4 % of a core, a server ingests that many)."""
        loop = asyncio.get_running_loop()
        while True:
            now = time.time()
            self._poll(now)
            if self.session.stream is None:
                wait = self.config.report_interval / 5  # nothing yet: packets wake us
            else:
                wait = self.session.next_wakeup(now) - time.time()
            wait = max(wait, 0.001)
            nap: asyncio.Future[None] = loop.create_future()
            self._nap, self._nap_until = nap, now + wait
            timer = loop.call_later(wait, _end_nap, nap)
            try:
                await nap
            finally:
                timer.cancel()
                self._nap = None
