"""Request limits of the admin service (issue 13).

A 64 MiB anonymous body was buffered whole, and trickled headers or bodies kept a
connection open past 75 s. The service itself now answers 413 for a body over its cap
before reading it (``Content-Length``, or counted while a chunked body streams), 408 for a
body that does not arrive in time, closes a connection whose request head does not, and
refuses connections over its concurrency limit (503).
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import AsyncIterator, Iterator
from pathlib import Path

import httpx
import pytest

from admin.config import AdminSettings
from admin.launcher import admin_server
from admin.setup import initialise
from tests.admin.world import World, ok
from tests.conftest import TEST_PASSWORD, login

CAP = 1024 * 1024  # the default max_body_bytes
HUGE = 8 * CAP
CHUNK = 64 * 1024
FORM = {"Content-Type": "application/x-www-form-urlencoded"}


#: The tests whose app has a 3 s body deadline; the others keep the default (30 s). Only the
#: stalled-body test needs a short one, and it builds no world: the world's own set-up
#: requests hit a short deadline on a loaded CI machine (0.5 s once: a POST /visits got 408;
#: 3 s once with the door's checks counted; 3 s again counted from the first read, a POST
#: /patients, on a two-core machine running the rest of the suite beside it).
SHORT_DEADLINE = frozenset({"test_a_body_that_stalls_times_out"})


@pytest.fixture
def settings(settings: AdminSettings, request: pytest.FixtureRequest) -> AdminSettings:
    if request.node.originalname in SHORT_DEADLINE:
        return settings.model_copy(update={"body_timeout_s": 3.0})
    return settings


class Body:
    """A request body that counts what the server pulled of it."""

    def __init__(self, size: int, stall_after: int | None = None) -> None:
        self.size, self.stall_after, self.pulled = size, stall_after, 0

    async def __aiter__(self) -> AsyncIterator[bytes]:
        while self.pulled < self.size:
            if self.stall_after is not None and self.pulled >= self.stall_after:
                await asyncio.sleep(3600)  # a client that stops sending
            self.pulled += CHUNK
            yield b"a" * CHUNK


async def test_a_body_over_the_cap_is_refused_before_it_is_read(
    client: httpx.AsyncClient, world: World
) -> None:
    for path, headers in (
        ("/auth/token", FORM),
        (f"/users/{world['doc1']}", {**world.headers["admin"], "Content-Type": "application/json"}),
    ):
        body = Body(HUGE)
        r = await asyncio.wait_for(
            client.request(
                "POST" if path == "/auth/token" else "PATCH",
                path,
                content=body,
                headers={**headers, "Content-Length": str(HUGE)},
            ),
            timeout=30,
        )
        assert r.status_code == 413, (path, r.status_code, r.text[:200])
        assert r.headers["content-type"] == "application/problem+json"
        assert r.headers["connection"] == "close"
        assert body.pulled == 0, (path, body.pulled)


async def test_a_chunked_body_is_cut_at_the_cap(client: httpx.AsyncClient, world: World) -> None:
    body = Body(HUGE)  # no Content-Length: sent chunked
    r = await asyncio.wait_for(client.post("/auth/token", content=body, headers=FORM), timeout=30)
    assert r.status_code == 413, r.text[:200]
    assert body.pulled <= CAP + CHUNK


async def test_a_body_that_stalls_times_out(client: httpx.AsyncClient) -> None:
    body = Body(4 * CHUNK, stall_after=CHUNK)
    started = time.monotonic()
    r = await asyncio.wait_for(
        client.post(
            "/auth/token", content=body, headers={**FORM, "Content-Length": str(4 * CHUNK)}
        ),
        timeout=20,
    )
    assert r.status_code == 408, r.text[:200]
    assert r.headers["connection"] == "close"
    assert time.monotonic() - started < 10  # the 3 s timeout, not the 20 s one


async def test_bodies_under_the_cap_work(client: httpx.AsyncClient, world: World) -> None:
    await login(client, "doc1")
    await ok(
        await client.patch(
            f"/users/{world['doc1']}",
            headers=world.headers["admin"],
            json={"display_name": "D" * 150},
        )
    )


# --- the real server: connection limits -------------------------------------------------------


def _recv_until_closed(sock: socket.socket, within: float) -> bytes:
    """What the server sends before it closes the connection, or raise TimeoutError."""
    sock.settimeout(0.2)
    data, deadline = b"", time.monotonic() + within
    while time.monotonic() < deadline:
        try:
            chunk = sock.recv(65536)
        except TimeoutError:
            continue
        except ConnectionResetError:
            return data
        if not chunk:
            return data
        data += chunk
    raise TimeoutError(f"connection still open after {within} s (got {data[:80]!r})")


def _trickle(sock: socket.socket, pieces: Iterator[bytes], every: float, within: float) -> bytes:
    """Send one piece every ``every`` s until the server closes; what it sent."""
    sock.settimeout(every)
    data, deadline = b"", time.monotonic() + within
    for piece in pieces:
        if time.monotonic() > deadline:
            raise TimeoutError(f"connection still open after {within} s (got {data[:80]!r})")
        try:
            sock.sendall(piece)
            chunk = sock.recv(65536)
        except TimeoutError:
            continue
        except (BrokenPipeError, ConnectionResetError):
            return data
        if not chunk:
            return data
        data += chunk
        if b"\r\n\r\n" in data and b"HTTP/1.1 408" in data:
            return data
    raise AssertionError("unreachable")


def _forever(piece: bytes) -> Iterator[bytes]:
    while True:
        yield piece


def test_the_served_service_limits_slow_and_excess_connections(tmp_path: Path, db_url: str) -> None:
    workdir = tmp_path / "served"
    settings = AdminSettings(
        workdir=workdir,
        database_url=db_url,
        argon2_time_cost=1,
        argon2_memory_kib=64,
        argon2_parallelism=1,
    )
    asyncio.run(initialise(settings, "admin", TEST_PASSWORD))
    env = {
        "TELEMED_DATABASE_URL": db_url,
        "TELEMED_ADMIN_HEADER_TIMEOUT_S": "2",
        "TELEMED_ADMIN_BODY_TIMEOUT_S": "2",
        "TELEMED_ADMIN_LIMIT_CONCURRENCY": "4",
    }
    with admin_server(workdir, env=env) as server:
        host, port = server.base_url.removeprefix("http://").split(":")
        address = (host, int(port))

        # Over the concurrency limit: refused with 503 while the idle connections last.
        idle = [socket.create_connection(address) for _ in range(4)]
        try:
            assert httpx.get(server.base_url + "/health").status_code == 503
        finally:
            for s in idle:
                s.close()
        deadline = time.monotonic() + 10
        while httpx.get(server.base_url + "/health").status_code != 200:
            assert time.monotonic() < deadline
            time.sleep(0.1)

        # A request head trickled a header line at a time: the connection is closed.
        with socket.create_connection(address) as s:
            s.sendall(b"GET /health HTTP/1.1\r\nHost: admin\r\n")
            _trickle(s, _forever(b"X-Slow: 1\r\n"), every=0.3, within=6)

        # A connection that sends nothing at all: closed too.
        with socket.create_connection(address) as s:
            _recv_until_closed(s, within=6)

        # A body trickled a byte at a time: 408, and the connection is closed.
        with socket.create_connection(address) as s:
            s.sendall(
                b"POST /auth/token HTTP/1.1\r\nHost: admin\r\n"
                b"Content-Type: application/x-www-form-urlencoded\r\nContent-Length: 1000\r\n\r\n"
            )
            got = _trickle(s, _forever(b"a"), every=0.3, within=8)
            assert got == b"" or got.startswith(b"HTTP/1.1 408"), got[:200]

        # A huge Content-Length: 413 at once, without the body being sent.
        with socket.create_connection(address) as s:
            s.sendall(
                b"POST /auth/token HTTP/1.1\r\nHost: admin\r\n"
                b"Content-Type: application/x-www-form-urlencoded\r\n"
                b"Content-Length: 67108864\r\n\r\n"
            )
            got = _recv_until_closed(s, within=5)
            assert got.startswith(b"HTTP/1.1 413"), got[:200]

        # And the service still answers.
        assert httpx.get(server.base_url + "/health").status_code == 200


async def test_the_body_deadline_counts_from_the_first_read() -> None:
    """Time the application spends before reading (the door's checks under load) is not
    the client's: a body ready at once is read after a delay longer than the deadline,
    and a body that stalls after the first read still gets its 408."""
    from starlette.applications import Starlette
    from starlette.requests import Request
    from starlette.responses import PlainTextResponse
    from starlette.routing import Route

    from shared.api.limits import BodyLimitMiddleware

    async def slow_then_read(request: Request) -> PlainTextResponse:
        await asyncio.sleep(0.6)  # past the 0.3 s deadline before the first read
        return PlainTextResponse(str(len(await request.body())))

    app = BodyLimitMiddleware(
        Starlette(routes=[Route("/", slow_then_read, methods=["POST"])]),
        max_body_bytes=CAP,
        body_timeout_s=0.3,
    )
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="http://t") as c:
        r = await c.post("/", content=b"x" * 1000)
        assert (r.status_code, r.text) == (200, "1000")
        stalled = Body(4 * CHUNK, stall_after=CHUNK)
        started = time.monotonic()
        r = await asyncio.wait_for(
            c.post("/", content=stalled, headers={"Content-Length": str(4 * CHUNK)}), 20
        )
        assert r.status_code == 408, r.text[:200]
        assert 0.6 + 0.3 <= time.monotonic() - started < 10
