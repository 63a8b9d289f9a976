"""Request limits: a body cap and deadline (ASGI), and slow-connection guards (uvicorn).

:class:`BodyLimitMiddleware` answers ``413`` for a body over the service's cap *before*
reading it when ``Content-Length`` says so, and counts a chunked body as it streams (cut
off at the cap); a body that does not arrive within its deadline is answered ``408``. Both
answers are problem JSON with ``Connection: close``, so the server drops the rest.

:class:`GuardedH11Protocol` is uvicorn's h11 protocol with the deadlines uvicorn lacks: a
connection whose request head (request line and headers) is not complete in
``header_timeout_s`` seconds, from its opening or from the previous response, is closed,
and so is one whose body is not complete in ``body_timeout_s`` (plus :data:`BODY_GRACE_S`)
after its head, even when nothing reads it. uvicorn's
own options give the rest: ``timeout_keep_alive`` (idle connections),
``h11_max_incomplete_event_size`` (the size of a request head) and ``limit_concurrency``
(503 beyond so many connections). The deadlines are read from the uvicorn ``Config``'s
attributes ``header_timeout_s`` and ``body_timeout_s`` (see ``admin serve``).
"""

from __future__ import annotations

import asyncio
from typing import Any

import h11
from starlette.exceptions import HTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

from shared.api.problems import problem_response

#: Seconds a request head may take (the default of :class:`GuardedH11Protocol`).
DEFAULT_HEADER_TIMEOUT_S = 10.0
#: Seconds a request body may take after its head.
DEFAULT_BODY_TIMEOUT_S = 30.0
#: The connection's body deadline is this much later than the body's own (a backstop: the
#: application's 408 from :class:`BodyLimitMiddleware` goes out first).
BODY_GRACE_S = 1.0
_CLOSE = {"Connection": "close"}


class BodyTooLarge(HTTPException):
    """The request body is over the cap (413); raised while it streams."""

    def __init__(self, cap: int) -> None:
        super().__init__(413, f"the request body is over {cap} bytes", headers=dict(_CLOSE))


class BodyTimeout(HTTPException):
    """The request body did not arrive in time (408)."""

    def __init__(self, seconds: float) -> None:
        super().__init__(408, f"the request body took over {seconds:g} s", headers=dict(_CLOSE))


class BodyLimitMiddleware:
    """Cap the size of HTTP request bodies and the time they may take.

    Parameters
    ----------
    app : ASGIApp
        The application.
    max_body_bytes : int
        The largest body accepted.
    body_timeout_s : float
        Seconds for the whole body to arrive, counted from the application's first read
        of it (time the application spends before reading, in the door's checks of the
        token for one, is not the client's; a client that trickles while nothing reads
        is the connection's business: :class:`GuardedH11Protocol`).

    Notes
    -----
    ``Content-Length`` over the cap: 413 without calling the application (nothing of the
    body is read). A chunked body: counted as the application reads it; past the cap the
    read raises :class:`BodyTooLarge`, which the service's HTTP error handler answers (or
    this middleware, if it reaches here before a response started). A body still
    incomplete at the deadline: :class:`BodyTimeout` (408) likewise. A malformed
    ``Content-Length`` is a 400.
    """

    def __init__(self, app: ASGIApp, max_body_bytes: int, body_timeout_s: float) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Refuse, or pass the request on with a counting, deadline-keeping ``receive``."""
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        try:
            declared = _content_length(scope)
        except ValueError:
            await _answer(scope, receive, send, 400, "the Content-Length header is not valid")
            return
        if declared is not None and declared > self.max_body_bytes:
            await _answer(scope, receive, send, 413, BodyTooLarge(self.max_body_bytes).detail)
            return
        loop = asyncio.get_running_loop()
        deadline: float | None = None  # set at the first read
        received = 0
        complete = False
        started = False

        async def limited_receive() -> Message:
            nonlocal received, complete, deadline
            if complete:  # the body is in: wait for the disconnect as long as it takes
                return await receive()
            if deadline is None:
                deadline = loop.time() + self.body_timeout_s
            remaining = deadline - loop.time()
            try:
                if remaining <= 0:
                    raise TimeoutError
                async with asyncio.timeout(remaining):
                    message = await receive()
            except TimeoutError:
                raise BodyTimeout(self.body_timeout_s) from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_body_bytes:
                    raise BodyTooLarge(self.max_body_bytes)
                complete = not message.get("more_body", False)
            else:
                complete = True
            return message

        async def watched_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, watched_send)
        except (BodyTooLarge, BodyTimeout) as exc:
            if started:
                raise
            await _answer(scope, receive, send, exc.status_code, exc.detail)


def _content_length(scope: Scope) -> int | None:
    """The request's declared body size; ``ValueError`` when malformed or contradictory."""
    values = {bytes(v).strip() for k, v in scope.get("headers", []) if k == b"content-length"}
    if not values:
        return None
    if len(values) > 1 or not all(v.isdigit() for v in values):
        raise ValueError("bad Content-Length")
    return int(values.pop())


async def _answer(scope: Scope, receive: Receive, send: Send, status: int, detail: str) -> None:
    slug = {400: "bad-request", 408: "request-timeout", 413: "payload-too-large"}[status]
    title = slug.replace("-", " ").capitalize()
    response = problem_response(status, title, detail, slug, headers=dict(_CLOSE))
    await response(scope, receive, send)


class GuardedH11Protocol(H11Protocol):
    """uvicorn's h11 protocol, with deadlines for the request head and body.

    Parameters
    ----------
    config : uvicorn.Config
        Its ``header_timeout_s`` and ``body_timeout_s`` attributes, if set, give the
        deadlines (else :data:`DEFAULT_HEADER_TIMEOUT_S`, :data:`DEFAULT_BODY_TIMEOUT_S`).
    *args, **kwargs
        As for :class:`uvicorn.protocols.http.h11_impl.H11Protocol`.
    """

    def __init__(self, config: Any, *args: Any, **kwargs: Any) -> None:
        super().__init__(config, *args, **kwargs)
        self.header_timeout_s = float(getattr(config, "header_timeout_s", DEFAULT_HEADER_TIMEOUT_S))
        self.body_timeout_s = float(getattr(config, "body_timeout_s", DEFAULT_BODY_TIMEOUT_S))
        self._deadline: asyncio.TimerHandle | None = None
        self._phase = ""

    def _arm(self, seconds: float) -> None:
        self._disarm()
        self._deadline = self.loop.call_later(seconds, self._expired)

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline.cancel()
            self._deadline = None

    def _expired(self) -> None:
        self._deadline = None
        if not self.transport.is_closing():
            self.transport.close()

    def _follow(self) -> None:
        """Set the deadline that the request's progress calls for."""
        state = self.conn.their_state
        if state is h11.SEND_BODY:
            if self._phase != "body":
                self._phase = "body"
                self._arm(self.body_timeout_s + BODY_GRACE_S)
        elif state is h11.IDLE:
            if self._phase != "head":
                self._phase = "head"
                self._arm(self.header_timeout_s + self.timeout_keep_alive)
        else:  # the request is in (DONE), or the connection is ending
            self._phase = "in"
            self._disarm()

    def connection_made(self, transport: Any) -> None:  # noqa: D102
        super().connection_made(transport)
        self._phase = "head"
        self._arm(self.header_timeout_s)

    def data_received(self, data: bytes) -> None:  # noqa: D102
        super().data_received(data)
        if not self.transport.is_closing():
            self._follow()

    def on_response_complete(self) -> None:  # noqa: D102
        super().on_response_complete()
        if not self.transport.is_closing():
            self._follow()

    def connection_lost(self, exc: Exception | None) -> None:  # noqa: D102
        self._disarm()
        super().connection_lost(exc)
