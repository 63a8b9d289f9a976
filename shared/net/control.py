"""The robot's end of the control channel: a WebSocket client over TLS.

:class:`ControlClient` sends requests (:mod:`shared.protocol.control`) and waits for their
replies, answers the server's clock probes at once (so the server's NTP-style offset
estimate sees the shortest path), and hands everything else the server pushes
(acknowledgements, requests) to the caller's handler. It does not reconnect by itself: the
daemon decides when to try again, and with which token.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import ssl
import time
from collections.abc import Awaitable, Callable
from typing import Any

import websockets
from websockets.asyncio.client import ClientConnection

from shared.protocol import control as msg

log = logging.getLogger(__name__)
Handler = Callable[[Any], Awaitable[None]]


class ControlRefused(Exception):
    """The server answered a request with an error."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(f"{code}: {detail}")
        self.code = code
        self.detail = detail


class ControlClient:
    """One connection of the control channel.

    Parameters
    ----------
    url : str
        ``wss://host:port/control``.
    token : str
        The robot's access token (bearer).
    ssl_context : ssl.SSLContext or None
        Trusting the hospital CA (``None`` for ``ws://`` in tests).
    on_message : callable
        Awaited with each pushed message (:class:`~shared.protocol.control.Stored`,
        :class:`~shared.protocol.control.Request`, an unsolicited error).
    """

    def __init__(
        self, url: str, token: str, ssl_context: ssl.SSLContext | None, on_message: Handler
    ) -> None:
        self.url = url
        self.token = token
        self.ssl_context = ssl_context
        self.on_message = on_message
        self.welcome: msg.Welcome | None = None
        self._ws: ClientConnection | None = None
        self._next_id = 0
        self._pending: dict[int, asyncio.Future[Any]] = {}
        self._reader: asyncio.Task[None] | None = None
        self.closed = asyncio.Event()

    async def connect(self, timeout: float = 10.0) -> None:  # noqa: ASYNC109
        """Open the connection and wait for the server's welcome."""
        self._ws = await websockets.connect(
            self.url,
            additional_headers={"Authorization": f"Bearer {self.token}"},
            ssl=self.ssl_context,
            open_timeout=timeout,
            max_size=msg.MAX_MESSAGE,
            ping_interval=5,
            ping_timeout=10,
        )
        first = msg.parse_server_message(await asyncio.wait_for(self._ws.recv(), timeout))
        if not isinstance(first, msg.Welcome):
            await self._ws.close()
            raise ConnectionError(f"the server opened with {first.type}, not a welcome")
        self.welcome = first
        self._reader = asyncio.create_task(self._read(), name="control-reader")

    async def _read(self) -> None:
        assert self._ws is not None
        try:
            async for text in self._ws:
                arrived = time.time()
                try:
                    m = msg.parse_server_message(text)
                except msg.ControlError as exc:
                    log.warning("unreadable control message from the server: %s", exc.code)
                    continue
                if isinstance(m, msg.ClockProbe):
                    reply = msg.ClockReply(t1=m.t1, t2=arrived, t3=time.time())
                    await self._ws.send(msg.encode(reply))
                    continue
                re = getattr(m, "re", None)
                fut = self._pending.pop(re, None) if re is not None else None
                if fut is not None:
                    if not fut.done():
                        fut.set_result(m)
                    continue
                try:
                    await self.on_message(m)
                except Exception:
                    log.exception("handling a %s from the server failed", m.type)
        except websockets.ConnectionClosed:
            pass
        finally:
            self.closed.set()
            for fut in self._pending.values():
                if not fut.done():
                    fut.set_exception(ConnectionError("control channel closed"))
            self._pending.clear()

    async def request(
        self,
        message_type: type[Any],
        /,
        timeout: float = 30.0,  # noqa: ASYNC109 (a per-request reply deadline)
        **fields: Any,
    ) -> Any:
        """Send a request of ``message_type`` and return its reply; raises :class:`ControlRefused`
        for an error reply and ``ConnectionError`` when the channel drops."""
        if self._ws is None or self.closed.is_set():
            raise ConnectionError("control channel closed")
        self._next_id += 1
        message = message_type(id=self._next_id, **fields)
        fut: asyncio.Future[Any] = asyncio.get_running_loop().create_future()
        self._pending[message.id] = fut
        try:
            await self._ws.send(msg.encode(message))
        except websockets.ConnectionClosed as exc:
            self._pending.pop(message.id, None)
            raise ConnectionError("control channel closed") from exc
        try:
            reply = await asyncio.wait_for(fut, timeout)
        except TimeoutError:
            self._pending.pop(message.id, None)
            raise ConnectionError(f"no reply to {message.type} in {timeout} s") from None
        if isinstance(reply, msg.Error):
            raise ControlRefused(reply.code, reply.detail)
        return reply

    async def aclose(self) -> None:
        """Close the connection (idempotent)."""
        if self._ws is not None:
            with contextlib.suppress(Exception):
                await self._ws.close()
        if self._reader is not None:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await asyncio.wait_for(self._reader, 5)
        self.closed.set()
