"""Readiness by the socket itself: a UDP port is ready once a process holds it."""

from __future__ import annotations

import asyncio
import socket
import subprocess
import time


def _held(host: str, port: int) -> bool:
    """Whether a UDP socket is bound to ``host:port`` (IPv4), read from ``/proc/net/udp``:
    looking, not binding, so the check never takes the port from the process that wants it."""
    want = f"{socket.htonl(int.from_bytes(socket.inet_aton(host), 'big')):08X}:{port:04X}"
    anywhere = f"00000000:{port:04X}"
    with open("/proc/net/udp") as f:
        next(f)
        return any(line.split()[1] in (want, anywhere) for line in f)


def wait_bound(
    *ports: int,
    host: str = "127.0.0.1",
    timeout: float = 60.0,
    process: subprocess.Popen[str] | None = None,
) -> None:
    """Return once every one of ``ports`` is bound by someone (the process under test);
    fail at ``timeout`` or when ``process`` exits first."""
    deadline = time.monotonic() + timeout
    while not all(_held(host, p) for p in ports):
        if process is not None and process.poll() is not None:
            raise AssertionError(f"exited ({process.returncode}) before binding {ports}")
        if time.monotonic() > deadline:
            raise AssertionError(f"UDP ports {ports} not bound within {timeout} s")
        time.sleep(0.02)


async def wait_bound_async(*ports: int, host: str = "127.0.0.1", within: float = 60.0) -> None:
    """:func:`wait_bound` for a socket bound by a task of the running event loop."""
    deadline = time.monotonic() + within
    while not all(_held(host, p) for p in ports):
        if time.monotonic() > deadline:
            raise AssertionError(f"UDP ports {ports} not bound within {within} s")
        await asyncio.sleep(0.01)
