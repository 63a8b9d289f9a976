"""UDP socket primitives of the media shells: asyncio datagram sockets, RTP/RTCP port pairs.

A session is an address and a port pair, RTP on an even port P and RTCP on P+1
(``docs/transport.md``); :func:`open_pair` binds both, or, for port 0, finds a free pair.
"""

from __future__ import annotations

import asyncio
import logging
import random
import socket
from collections import deque
from collections.abc import Callable
from typing import Any, cast

#: ``(host, port)``; IPv6 peers arrive as 4-tuples and are passed through unchanged.
Address = tuple[str, int]
DatagramHandler = Callable[[bytes, Any], None]

log = logging.getLogger(__name__)

#: The port range searched for free pairs (above the usual registered services, below
#: Linux's default ephemeral range).
_SEARCH = (20_000, 32_768)
#: The ranges :func:`free_udp_ports` handed out lately in this process, ``(first, count)``: a
#: later pick avoids them, so ranges a caller takes one after another before binding any (a
#: server's media ports, then the link in front of it) never overlap.
_RECENT: deque[tuple[int, int]] = deque(maxlen=16)


def ephemeral_ports() -> tuple[int, int]:
    """The system's ephemeral port range (Linux's ``ip_local_port_range``; its default
    ``32768 60999`` elsewhere)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            low, high = (int(v) for v in f.read().split())
    except (OSError, ValueError):
        return 32_768, 60_999
    return low, high


def free_udp_ports(count: int = 2, host: str = "127.0.0.1") -> int:
    """An even port P with P .. P+count-1 all free on ``host`` (for RTP/RTCP pairs).

    The ports are released again before this returns: a test helper, racy by nature;
    services bind through :func:`open_pair`, which holds what it finds. The search stays
    below the system's ephemeral range (:func:`ephemeral_ports`), so a port found free is not
    handed, before its user binds it, to some process's outgoing socket; nor does it overlap
    the last ranges this process was handed (:data:`_RECENT`).
    """
    rng = random.SystemRandom()
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    low, high = _SEARCH[0], min(_SEARCH[1], ephemeral_ports()[0]) - count
    if high <= low:
        low, high = 1024, ephemeral_ports()[0] - count
    for _ in range(200):
        base = rng.randrange(low, high, 2)
        if any(base < first + n and first < base + count for first, n in _RECENT):
            continue
        socks = []
        try:
            for i in range(count):
                s = socket.socket(family, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind((host, base + i))
            _RECENT.append((base, count))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise OSError(f"no {count} consecutive free UDP ports on {host}")


class DatagramSocket(asyncio.DatagramProtocol):
    """One UDP socket; every datagram goes to ``on_datagram(data, addr)``.

    A failing handler is logged once and counted (:attr:`errors`), never stops the socket;
    so are ICMP errors (e.g. port unreachable before the peer is up).
    """

    def __init__(self, on_datagram: DatagramHandler) -> None:
        self.on_datagram = on_datagram
        self.transport: asyncio.DatagramTransport | None = None
        self.errors = 0
        self.handler_errors = 0

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: Any) -> None:
        try:
            self.on_datagram(data, addr)
        except Exception:  # a bug must not stop the session: count it, say it once
            self.handler_errors += 1
            if self.handler_errors == 1:
                log.exception("datagram handler failed (further failures only counted)")

    def error_received(self, exc: Exception) -> None:
        self.errors += 1  # e.g. ICMP port unreachable before the peer is up: keep going

    def send(self, data: bytes, addr: Any) -> None:
        """Send one datagram (dropped when closed or when ``addr`` is unknown)."""
        if addr is not None and self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, addr)

    @property
    def port(self) -> int:
        """The bound local port."""
        if self.transport is None:
            raise RuntimeError("socket not open")
        return int(self.transport.get_extra_info("sockname")[1])

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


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


async def open_socket(local: Address, on_datagram: DatagramHandler) -> DatagramSocket:
    """Bind one UDP socket on ``local`` (port 0: any) with widened buffers."""
    loop = asyncio.get_running_loop()
    sock = DatagramSocket(on_datagram)
    transport, _ = await loop.create_datagram_endpoint(lambda: sock, local_addr=local)
    widen_buffers(transport)
    return sock


async def open_pair(
    local: Address, on_rtp: DatagramHandler, on_rtcp: DatagramHandler
) -> tuple[DatagramSocket, DatagramSocket]:
    """Bind RTP on ``local`` and RTCP on its port + 1; port 0 finds a free even pair.

    Raises
    ------
    OSError
        A port is taken (or, for port 0, no free pair was found).
    """
    host, port = local[0], local[1]
    candidates = [port] if port else random.SystemRandom().sample(range(*_SEARCH, 2), 64)
    error: OSError | None = None
    for base in candidates:
        try:
            rtp = await open_socket((host, base), on_rtp)
        except OSError as exc:
            error = exc
            continue
        try:
            rtcp = await open_socket((host, base + 1), on_rtcp)
        except OSError as exc:
            rtp.close()
            error = exc
            continue
        return rtp, rtcp
    assert error is not None
    raise error
