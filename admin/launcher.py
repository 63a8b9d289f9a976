"""Start ``telemed admin serve`` as a child process on loopback and wait until it answers.

Used by the benchmark and the end-to-end tests, which exercise the real server (uvicorn,
sockets, TLS) rather than an in-process transport.
"""

from __future__ import annotations

import os
import random
import socket
import ssl
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import httpx

#: Where :func:`free_port` looks (its top lowered to the ephemeral range's start).
_SEARCH = (20_000, 32_768)
#: Starts :func:`admin_server` makes when the port it chose was taken before the child bound it.
BIND_ATTEMPTS = 5


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that was free a moment ago, for a child process to listen on.

    Racy by nature (the port is released before the child binds it), so it is drawn at
    random below the system's ephemeral range: no process's outgoing connection or port-0
    socket is handed it meanwhile, only another such pick could take it, and callers that
    start a server retry on a port found taken (:func:`address_in_use`). In-process servers
    bind port 0 and pass the socket on instead.
    """
    from shared.net.udp import ephemeral_ports

    rng = random.SystemRandom()
    low, high = _SEARCH[0], min(_SEARCH[1], ephemeral_ports()[0])
    if high <= low:
        low, high = 1024, ephemeral_ports()[0]
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    for _ in range(200):
        port = rng.randrange(low, high)
        with socket.socket(family) as s:
            try:
                s.bind((host, port))
            except OSError:
                continue
            return port
    raise RuntimeError(f"no free TCP port on {host} in {low}-{high}")


def address_in_use(output: str) -> bool:
    """Whether a server's output says its port was taken (uvicorn's bind error, the file
    server's and the health endpoint's one-line errors)."""
    text = output.lower()
    return any(
        s in text
        for s in ("address already in use", "errno 98", "could not listen", "cannot serve health")
    )


@dataclass(frozen=True)
class RunningServer:
    base_url: str
    ca_file: Path | None
    process: subprocess.Popen[bytes]


@contextmanager
def admin_server(
    workdir: Path,
    *,
    tls: bool = False,
    env: dict[str, str] | None = None,
    workers: int = 1,
    timeout_s: float = 60.0,
) -> Iterator[RunningServer]:
    """Serve ``workdir`` (already initialised) until the block ends (on a port of
    :func:`free_port`; another, up to :data:`BIND_ATTEMPTS` starts, when it was taken)."""
    for attempt in range(BIND_ATTEMPTS):
        try:
            with _admin_server(workdir, free_port(), tls, env, workers, timeout_s) as server:
                yield server
            return
        except _PortTaken:
            if attempt == BIND_ATTEMPTS - 1:
                raise RuntimeError(f"admin server: no free port in {BIND_ATTEMPTS} tries") from None


class _PortTaken(Exception):
    """The child could not listen: its port was taken after :func:`free_port` chose it."""


@contextmanager
def _admin_server(
    workdir: Path, port: int, tls: bool, env: dict[str, str] | None, workers: int,
    timeout_s: float,
) -> Iterator[RunningServer]:  # fmt: skip
    args = [
        sys.executable,
        "-m",
        "admin",
        "serve",
        "--workdir",
        str(workdir),
        "--port",
        str(port),
        "--tls" if tls else "--no-tls",
        "--workers",
        str(workers),
    ]
    full_env = {**os.environ, **(env or {})}
    proc = subprocess.Popen(  # noqa: S603 (our own interpreter and arguments)
        args,
        env=full_env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    scheme = "https" if tls else "http"
    ca = workdir / "tls" / "ca.pem" if tls else None
    server = RunningServer(f"{scheme}://127.0.0.1:{port}", ca, proc)
    try:
        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                err = proc.stderr.read().decode(errors="replace") if proc.stderr else ""
                if address_in_use(err):
                    raise _PortTaken(port)
                raise RuntimeError(f"admin server exited with {proc.returncode}: {err[-2000:]}")
            try:
                verify: ssl.SSLContext | bool = (
                    ssl.create_default_context(cafile=str(ca)) if ca else True
                )
                if (
                    httpx.get(server.base_url + "/health", verify=verify, timeout=1).status_code
                    == 200
                ):
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise RuntimeError("admin server did not become healthy in time")
            time.sleep(0.2)
        yield server
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if proc.stderr:
            proc.stderr.close()
