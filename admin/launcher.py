"""Start ``telemed admin serve`` as a child process on loopback and wait until it answers.

Used by the benchmark and the end-to-end tests, which exercise the real server (uvicorn,
sockets, TLS) rather than an in-process transport.
"""

from __future__ import annotations

import os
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


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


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
    """Serve ``workdir`` (already initialised) until the block ends."""
    port = free_port()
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
