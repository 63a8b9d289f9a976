"""asyncio shells around :mod:`shared.protocol.session`: a session's two UDP sockets.

Symmetric RTP: each side sends from the sockets it receives on, and the receiver answers to
the addresses the sender's authenticated packets came from, so NAT boxes and relays in the
middle work, and so does a robot that changes access point.
"""

from __future__ import annotations

import asyncio
import logging
import random
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

from shared.protocol.session import ReceiverConfig, ReceiverSession, SenderConfig, SenderSession
from shared.sim.stream import SyntheticStream

Address = tuple[str, int]
log = logging.getLogger(__name__)


def free_udp_ports(count: int = 2, host: str = "127.0.0.1") -> int:
    """An even port P with P .. P+count-1 all free on ``host`` (for RTP/RTCP pairs)."""
    rng = random.SystemRandom()
    for _ in range(200):
        base = rng.randrange(20_000, 60_000, 2)
        socks = []
        try:
            for i in range(count):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no {count} consecutive free UDP ports on {host}")


class _Socket(asyncio.DatagramProtocol):
    def __init__(self, on_datagram: Callable[[bytes, Address], None]) -> None:
        self.on_datagram = on_datagram
        self.transport: asyncio.DatagramTransport | None = None
        self.errors = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: Address) -> None:
        try:
            self.on_datagram(data, addr)
        except Exception:  # a bug must not stop the session: count it, say it once
            self.errors += 1
            if self.errors == 1:
                log.exception("datagram handler failed (further failures only counted)")

    def error_received(self, exc: Exception) -> None:
        self.errors += 1  # e.g. ICMP port unreachable before the peer is up: keep going

    def send(self, data: bytes, addr: Address) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, addr)


async def _open(local: Address, on_datagram: Callable[[bytes, Address], None]) -> _Socket:
    loop = asyncio.get_running_loop()
    sock = _Socket(on_datagram)
    transport, _ = await loop.create_datagram_endpoint(lambda: sock, local_addr=local)
    widen_buffers(transport)
    return sock


def widen_buffers(transport: asyncio.BaseTransport, size: int = 1 << 21) -> None:
    """Ask for 2 MiB socket buffers: a key frame of four cameras arrives as one burst
    (the kernel caps the request at ``net.core.rmem_max``)."""
    raw = transport.get_extra_info("socket")
    if raw is not None:
        for option in (socket.SO_RCVBUF, socket.SO_SNDBUF):
            try:
                raw.setsockopt(socket.SOL_SOCKET, option, size)
            except OSError:
                pass


def _close(*socks: _Socket) -> None:
    for s in socks:
        if s.transport is not None:
            s.transport.close()


@dataclass(slots=True)
class StreamPlan:
    """What a test sender sends: ``duration`` seconds of a synthetic stream, then a drain."""

    duration: float
    stream: SyntheticStream
    drain: float = 1.0


async def send_stream(
    to: Address,
    device_key: bytes,
    plan: StreamPlan,
    config: SenderConfig | None = None,
    bind_host: str | None = None,
) -> dict[str, Any]:
    """Send a synthetic stream to ``to`` (RTP) / ``to+1`` (RTCP); returns the sender's counts.

    The sender answers NACKs and key-frame requests throughout, keeps answering for
    ``plan.drain`` seconds after its last frame, then sends BYE.
    """
    cfg = config or SenderConfig()
    session = SenderSession(device_key, cfg, time.time())
    host = bind_host or ("::" if ":" in to[0] else "0.0.0.0")  # noqa: S104 (any local address)
    rtcp_to = (to[0], to[1] + 1)

    def on_feedback(data: bytes, addr: Address) -> None:
        for rtx in session.on_rtcp(data, time.time()):
            rtp.send(rtx, to)

    rtp = await _open((host, 0), lambda d, a: None)
    rtcp_sock = await _open((host, 0), on_feedback)
    video = plan.stream
    start = time.time()
    next_report = start
    n_frames = round(plan.duration * video.fps)
    try:
        for i in range(n_frames):
            at = start + i / video.fps
            delay = at - time.time()
            if delay > 0:
                await asyncio.sleep(delay)
            now = time.time()
            if now >= next_report:
                rtcp_sock.send(session.report(now), rtcp_to)
                next_report = now + (0.05 if now - start < 0.5 else 0.5)
            au, key = video.next(now, key=session.key_frame_requested)
            for datagram in session.send_frame(au, key, now):
                rtp.send(datagram, to)
        end = time.time() + plan.drain
        while time.time() < end:
            rtcp_sock.send(session.report(time.time()), rtcp_to)
            await asyncio.sleep(min(0.25, max(0.0, end - time.time())))
        for _ in range(3):  # BYE may be lost too
            rtcp_sock.send(session.bye(), rtcp_to)
            await asyncio.sleep(0.02)
    finally:
        _close(rtp, rtcp_sock)
    return session.stats()


async def receive_stream(
    listen: Address,
    device_key: bytes,
    duration: float,
    config: ReceiverConfig | None = None,
    ready: asyncio.Event | None = None,
) -> dict[str, Any]:
    """Receive one session on ``listen`` (RTP) / ``listen+1`` (RTCP) until BYE or
    ``duration`` seconds; returns the receiver's counts."""
    cfg = config or ReceiverConfig()
    session = ReceiverSession(device_key, cfg, time.time())

    def on_rtp(data: bytes, addr: Address) -> None:
        session.on_rtp(data, addr, time.time())

    def on_rtcp(data: bytes, addr: Address) -> None:
        session.on_rtcp(data, addr, time.time())

    rtp = await _open(listen, on_rtp)
    rtcp_sock = await _open((listen[0], listen[1] + 1), on_rtcp)
    if ready is not None:
        ready.set()
    end = time.time() + duration
    try:
        while not session.bye and time.time() < end:
            now = time.time()
            for datagram in session.poll(now):
                rtcp_sock.send(datagram, session.peer_rtcp)
            wait = min(session.next_wakeup(now), end) - time.time()
            await asyncio.sleep(max(wait, 0.001))
    finally:
        _close(rtp, rtcp_sock)
    stats = session.finish(time.time())
    stats["bye"] = session.bye
    return stats
