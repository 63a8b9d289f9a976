"""The robot daemon's health endpoint: ``GET /health`` (``telemed robot run --health``).

A tiny HTTP/1.1 server on the daemon's own event loop (``asyncio.start_server``): one
request per connection, no TLS, no authentication, so it answers on loopback by default and
says nothing a passer-by may not know: states, ids and counts, never PHI (no patient, no
wristband code, no vitals)::

    {"state": "in-visit", "visit": "<encounter id>" | null,
     "spool": {"bytes": N, "units_pending": N, "records_pending": N, "near_full": false},
     "link": {"connected": true},
     "last_error": {"code": "server-unreachable", "at": "2027-03-01T09:00:00Z"} | null}

States: ``idle`` (no booking due), ``travelling`` (a booking due: on the way to the
bedside, waiting for its start), ``positioning`` (at the bedside: the patient's
confirmation, then the distance), ``in-visit`` (capturing), ``uploading`` (capture over,
the spool draining to the server), ``fault`` (the last visit failed: ``last_error`` says
why, until the next booking). Other paths answer 404, other methods 405, garbage 400, as
RFC 9457 problem JSON. Why not FastAPI + uvicorn: uvicorn's ``serve()`` installs its own
SIGINT/SIGTERM handlers over the daemon's, and one route needs no framework.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from datetime import UTC, datetime
from typing import Any

from shared.errors import InputError

log = logging.getLogger(__name__)
STATES = ("idle", "travelling", "positioning", "in-visit", "uploading", "fault")
#: A request's line and headers must arrive within this long, and fit in this many bytes.
READ_TIMEOUT_S = 5.0
MAX_HEAD = 8192
_REASONS = {200: "OK", 400: "Bad Request", 404: "Not Found", 405: "Method Not Allowed"}


def _iso(ts: float) -> str:
    return datetime.fromtimestamp(ts, UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


class DaemonStatus:
    """What the daemon is doing, read by the health endpoint.

    Parameters
    ----------
    spool : Spool
        The robot's spool (its size and what it still holds).

    Attributes
    ----------
    state : str
        The daemon's own state between visits (one of :data:`STATES`); during a visit the
        visit's (``run.state``) wins.
    run : VisitRun or None
        The visit running now.
    last_error : (str, float) or None
        The daemon's newest failure: a code and its Unix time.
    """

    def __init__(self, spool: Any) -> None:
        self.spool = spool
        self.state = "idle"
        self.run: Any = None
        self.last_error: tuple[str, float] | None = None

    def set(self, state: str) -> None:
        if state not in STATES:
            raise ValueError(f"unknown daemon state {state!r}")
        if state != self.state:
            log.info("daemon state: %s", state)
        self.state = state

    def error(self, code: str) -> None:
        """Remember a failure (a code such as ``wrong-patient``; never PHI)."""
        self.last_error = (code, time.time())

    def snapshot(self) -> dict[str, Any]:
        """The health JSON (touches the spool's database: call it off the event loop)."""
        run, state, error = self.run, self.state, self.last_error
        visit, connected = None, False
        if run is not None:
            if run.state in STATES and run.state != "idle":
                state = run.state
            visit = run.visit_id
            connected = bool(run.connected.is_set())
            mine = run.last_error
            if mine is not None and (error is None or mine[1] >= error[1]):
                error = mine
        units, records = self.spool.pending_totals()
        return {
            "state": state,
            "visit": visit,
            "spool": {
                "bytes": int(self.spool.used_bytes()),
                "units_pending": units,
                "records_pending": records,
                "near_full": bool(self.spool.near_full),
            },
            "link": {"connected": connected},
            "last_error": None if error is None else {"code": error[0], "at": _iso(error[1])},
        }


def parse_listen(text: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:PORT`` for IPv6; port 0: any free one).

    Raises
    ------
    InputError
        Not of that form.
    """
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise InputError(f"--health wants HOST:PORT (e.g. 127.0.0.1:8447), not {text!r}")
    return host, int(port)


def _problem(status: int, detail: str) -> dict[str, Any]:
    slug = {400: "bad-request", 404: "not-found", 405: "method-not-allowed"}[status]
    return {
        "type": f"urn:telemed:problem:{slug}",
        "title": _REASONS[status],
        "status": status,
        "detail": detail,
    }


class HealthServer:
    """``GET /health`` on ``host:port`` for a :class:`DaemonStatus`.

    Use ``await start()`` then ``await aclose()``; :attr:`port` is the bound port.
    """

    def __init__(self, status: DaemonStatus, host: str, port: int) -> None:
        self.status = status
        self.host, self.port = host, port
        self._server: asyncio.Server | None = None

    async def start(self) -> None:
        """Listen.

        Raises
        ------
        InputError
            The address cannot be bound.
        """
        try:
            self._server = await asyncio.start_server(
                self._handle, self.host, self.port, limit=MAX_HEAD
            )
        except OSError as exc:
            raise InputError(
                f"cannot serve health on {self.host}:{self.port}: {exc.strerror}"
            ) from None
        self.port = int(self._server.sockets[0].getsockname()[1])
        log.info("health: http://%s:%d/health", self.host, self.port)

    async def aclose(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(server.wait_closed(), 2.0)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            async with asyncio.timeout(READ_TIMEOUT_S):
                head = await reader.readuntil(b"\r\n\r\n")
            status, body, extra, method = await self._answer(head)
        except (TimeoutError, asyncio.IncompleteReadError, asyncio.LimitOverrunError):
            status, body, extra, method = 400, _problem(400, "no complete request head"), {}, ""
        except ConnectionError:
            writer.close()
            return
        try:
            await self._reply(writer, status, body, extra, head_only=method == "HEAD")
        except ConnectionError:
            pass
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

    async def _answer(self, head: bytes) -> tuple[int, dict[str, Any], dict[str, str], str]:
        """(status, JSON body, extra headers, method) for a request head."""
        line = head.split(b"\r\n", 1)[0].decode("latin-1")
        parts = line.split(" ")
        if len(parts) != 3 or not parts[2].startswith("HTTP/1."):
            return 400, _problem(400, "not an HTTP/1.x request line"), {}, ""
        method, target = parts[0], parts[1]
        if target.split("?", 1)[0] != "/health":
            return 404, _problem(404, "this robot serves /health only"), {}, method
        if method not in ("GET", "HEAD"):
            detail = f"{method[:16]} is not allowed here"
            return 405, _problem(405, detail), {"Allow": "GET, HEAD"}, method
        return 200, await asyncio.to_thread(self.status.snapshot), {}, method

    @staticmethod
    async def _reply(
        writer: asyncio.StreamWriter,
        status: int,
        body: dict[str, Any],
        extra: dict[str, str],
        *,
        head_only: bool = False,
    ) -> None:
        payload = json.dumps(body, separators=(",", ":")).encode()
        media = "application/json" if status == 200 else "application/problem+json"
        lines = [
            f"HTTP/1.1 {status} {_REASONS[status]}",
            f"Content-Type: {media}",
            f"Content-Length: {len(payload)}",
            "Cache-Control: no-store",
            "Connection: close",
            *(f"{k}: {v}" for k, v in extra.items()),
        ]
        writer.write(("\r\n".join(lines) + "\r\n\r\n").encode("latin-1"))
        if not head_only:
            writer.write(payload)
        await writer.drain()
