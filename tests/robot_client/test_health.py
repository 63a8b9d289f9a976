"""The robot daemon's health endpoint: the JSON, the HTTP edges (problem JSON), and a daemon
that serves it while its admin service is away and stops cleanly on SIGTERM."""

from __future__ import annotations

import asyncio
import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest

from robot_client import health
from robot_client.health import DaemonStatus, HealthServer, parse_listen
from robot_client.pipeline import EncodedUnit
from robot_client.spool import Spool
from shared.errors import InputError
from shared.security.tls import ensure_local_tls

KEY = bytes(range(32))


class _Run:
    """A visit as the status sees it."""

    def __init__(self) -> None:
        self.state = "in-visit"
        self.visit_id = str(uuid.uuid4())
        self.connected = asyncio.Event()
        self.last_error: tuple[str, float] | None = None


async def _get(port: int, raw: bytes) -> tuple[int, dict[str, str], bytes]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(raw)
    await writer.drain()
    data = await reader.read()
    writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode().split("\r\n")
    headers = dict(line.split(": ", 1) for line in lines[1:])
    return int(lines[0].split()[1]), headers, body


async def test_status_and_http(tmp_path: Path) -> None:
    spool = Spool(tmp_path / "spool", KEY, 1 << 20)
    status = DaemonStatus(spool)
    server = HealthServer(status, "127.0.0.1", 0)
    await server.start()
    try:
        code, headers, body = await _get(server.port, b"GET /health HTTP/1.1\r\nHost: x\r\n\r\n")
        assert code == 200 and headers["Content-Type"] == "application/json"
        assert json.loads(body) == {
            "state": "idle", "visit": None,
            "spool": {"bytes": 0, "units_pending": 0, "records_pending": 0, "near_full": False},
            "link": {"connected": False}, "last_error": None,
        }  # fmt: skip
        run = _Run()
        status.run = run
        spool.put_units("cap", [EncodedUnit("camera-1", 0, b"x" * 1000, True, 1.0)])
        spool.put_record("cap", "sensors", {"readings": []})
        run.connected.set()
        status.error("admin-unreachable")
        run.last_error = ("server-unreachable", time.time() + 1)
        got = json.loads((await _get(server.port, b"GET /health?x=1 HTTP/1.0\r\n\r\n"))[2])
        assert got["state"] == "in-visit" and got["visit"] == run.visit_id
        assert got["link"] == {"connected": True}
        assert got["spool"]["units_pending"] == 1 and got["spool"]["records_pending"] == 1
        assert got["spool"]["bytes"] > 1000 and got["spool"]["near_full"] is False
        assert got["last_error"]["code"] == "server-unreachable"
        assert got["last_error"]["at"].endswith("Z")
        run.state = "idle"  # a visit not started yet: the daemon's own state shows
        status.set("travelling")
        assert (
            json.loads((await _get(server.port, b"GET /health HTTP/1.1\r\n\r\n"))[2])["state"]
            == "travelling"
        )
        with pytest.raises(ValueError):
            status.set("dancing")

        code, headers, body = await _get(server.port, b"HEAD /health HTTP/1.1\r\n\r\n")
        assert code == 200 and body == b"" and int(headers["Content-Length"]) > 0
        code, headers, body = await _get(server.port, b"GET /visits HTTP/1.1\r\n\r\n")
        assert code == 404 and headers["Content-Type"] == "application/problem+json"
        assert json.loads(body)["type"] == "urn:telemed:problem:not-found"
        code, headers, body = await _get(server.port, b"POST /health HTTP/1.1\r\n\r\n")
        assert code == 405 and headers["Allow"] == "GET, HEAD"
        assert json.loads(body)["status"] == 405
        code, _, body = await _get(server.port, b"hello there\r\n\r\n")
        assert code == 400 and json.loads(body)["title"] == "Bad Request"
        code, _, _ = await _get(server.port, b"GET /" + b"a" * 10_000 + b" HTTP/1.1\r\n\r\n")
        assert code == 400  # a head longer than MAX_HEAD
    finally:
        await server.aclose()
        spool.close()


async def test_a_client_that_sends_nothing_is_cut_off(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(health, "READ_TIMEOUT_S", 0.2)
    spool = Spool(tmp_path / "spool", KEY, 1 << 20)
    server = HealthServer(DaemonStatus(spool), "127.0.0.1", 0)
    await server.start()
    try:
        reader, writer = await asyncio.open_connection("127.0.0.1", server.port)
        writer.write(b"GET /health HTTP/1.1\r\n")  # and never the blank line
        data = await asyncio.wait_for(reader.read(), 3)
        assert data.startswith(b"HTTP/1.1 400 ")
        writer.close()
    finally:
        await server.aclose()
        spool.close()


def test_parse_listen_and_busy_port() -> None:
    assert parse_listen("127.0.0.1:8447") == ("127.0.0.1", 8447)
    assert parse_listen("[::1]:0") == ("::1", 0)
    for bad in ("8447", "127.0.0.1:", ":80", "host:99999", "host:http"):
        with pytest.raises(InputError):
            parse_listen(bad)

    async def busy() -> None:
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            s.listen()
            server = HealthServer(DaemonStatus(None), "127.0.0.1", s.getsockname()[1])
            with pytest.raises(InputError, match="cannot serve health"):
                await server.start()

    asyncio.run(busy())


def _credentials(tmp_path: Path, admin_port: int) -> Path:
    ca = ensure_local_tls(tmp_path / "tls").ca_cert.read_text()
    path = tmp_path / "robot.json"
    path.write_text(json.dumps({
        "robot_id": str(uuid.uuid4()), "serial_number": "R-1", "client_secret": "s",
        "device_key_hex": KEY.hex(), "ca_pem": ca,
        "admin_url": f"https://127.0.0.1:{admin_port}",
        "server_url": f"https://127.0.0.1:{admin_port}",
    }))  # fmt: skip
    path.chmod(0o600)
    return path


@contextmanager
def _refusing_port() -> Iterator[int]:
    """A TCP port on 127.0.0.1 that refuses connections while the block runs: bound by this
    socket, which never listens (so no other process can start listening there)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        yield int(s.getsockname()[1])


def _health_port(
    proc: subprocess.Popen[bytes], lines: list[bytes], timeout: float
) -> tuple[int, threading.Thread]:
    """The port the daemon's health endpoint bound (``--health 127.0.0.1:0``), read from its
    log line, and the thread that collects its stderr into ``lines`` until it ends."""
    seen: queue.Queue[bytes | None] = queue.Queue()

    def pump() -> None:
        assert proc.stderr is not None
        for line in proc.stderr:
            lines.append(line)
            seen.put(line)
        seen.put(None)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    end = time.monotonic() + timeout
    while True:
        try:
            line = seen.get(timeout=max(0.0, end - time.monotonic()))
        except queue.Empty:
            raise AssertionError(f"no health endpoint within {timeout} s") from None
        if line is None:
            raise AssertionError(f"the daemon exited first: {b''.join(lines).decode()[-1500:]}")
        found = re.search(rb"health: http://127\.0\.0\.1:(\d+)/health", line)
        if found:
            return int(found.group(1)), reader


def _telemed(*args: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(  # noqa: S603 (our own interpreter)
        [sys.executable, "-m", "shared.cli_entry", *args],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, stdin=subprocess.DEVNULL,
        start_new_session=True,
    )  # fmt: skip


def test_daemon_serves_health_without_its_admin_and_stops_on_sigterm(tmp_path: Path) -> None:
    with _refusing_port() as nobody:
        creds = _credentials(tmp_path, nobody)  # nobody listens there
        _daemon_without_its_admin(tmp_path, creds)


def _daemon_without_its_admin(tmp_path: Path, creds: Path) -> None:
    proc = _telemed("robot", "run", "--workdir", str(tmp_path / "robot"), "--credentials",
                    str(creds), "--health", "127.0.0.1:0")  # fmt: skip
    lines: list[bytes] = []
    try:
        port, reader = _health_port(proc, lines, 60)
        body: dict[str, Any] = {}
        end = time.monotonic() + 60
        while time.monotonic() < end and proc.poll() is None:
            try:
                body = httpx.get(f"http://127.0.0.1:{port}/health", timeout=2).json()
            except httpx.HTTPError:
                body = {}
            if body.get("last_error"):
                break
            time.sleep(0.2)
        assert body.get("state") == "idle", (body, proc.poll())
        assert body["last_error"]["code"] == "admin-unreachable" and body["visit"] is None
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=20)
        reader.join(20)  # the rest of stderr
        err = b"".join(lines)
        assert proc.returncode == 0, err.decode()[-1500:]
        assert b"Traceback" not in err
        with pytest.raises(httpx.HTTPError):  # the endpoint went with the daemon
            httpx.get(f"http://127.0.0.1:{port}/health", timeout=2)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def test_bad_health_address_is_one_line(tmp_path: Path) -> None:
    with _refusing_port() as nobody:
        creds = _credentials(tmp_path, nobody)
    proc = _telemed("robot", "run", "--workdir", str(tmp_path / "robot"), "--credentials",
                    str(creds), "--health", "nowhere")  # fmt: skip
    _, err = proc.communicate(timeout=60)
    assert proc.returncode != 0
    lines = err.decode().strip().splitlines()
    assert len(lines) == 1 and "HOST:PORT" in lines[0], lines
