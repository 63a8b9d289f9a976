"""Authentication at the door: a pure ASGI middleware.

Every HTTP request and every WebSocket handshake outside the service's public paths must
carry a valid ``Authorization: Bearer`` access token, checked (signature, issuer, audience,
expiry) before routing and before the body is read or validated. Otherwise an HTTP request
is answered 401 with problem JSON, and a WebSocket is closed with code
:data:`WS_CLOSE_UNAUTHORIZED` before it is accepted (the application never sees it). The
verified :class:`~shared.security.tokens.Claims` are left in ``scope["state"]["claims"]``;
the route dependencies then load the account and check that it is still active.
"""

from __future__ import annotations

import json
import uuid
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from starlette.types import ASGIApp, Receive, Scope, Send

from shared.api.problems import PROBLEM_MEDIA_TYPE, TYPE_PREFIX
from shared.errors import AuthenticationError
from shared.security.tokens import verify_access_token

#: WebSocket close code for a missing or bad token (the private 4000 range, 4000 + HTTP 401).
WS_CLOSE_UNAUTHORIZED = 4401


class BearerAuthMiddleware:
    """Refuse unauthenticated HTTP requests (401) and WebSockets (close 4401).

    Parameters
    ----------
    app : ASGIApp
        The application behind the door.
    verify_key : Ed25519PublicKey
        Public half of the token signing key.
    public_paths : frozenset of str
        Exact paths reachable without a token (health, the sign-in endpoints, the docs).

    Notes
    -----
    Every HTTP and WebSocket scope gets a fresh ``scope["state"]["request_id"]``; other
    scopes (``lifespan``) pass through untouched.
    """

    def __init__(
        self, app: ASGIApp, verify_key: Ed25519PublicKey, public_paths: frozenset[str]
    ) -> None:
        self.app = app
        self.verify_key = verify_key
        self.public_paths = public_paths

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        """Check the bearer token of ``scope``, then call the application or refuse."""
        kind = scope["type"]
        if kind not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        state = scope.setdefault("state", {})
        state["request_id"] = uuid.uuid4().hex
        if scope["path"] in self.public_paths:
            await self.app(scope, receive, send)
            return
        try:
            state["claims"] = verify_access_token(self.verify_key, _bearer(scope))
        except AuthenticationError as exc:
            if kind == "websocket":
                await _close_websocket(receive, send)
            else:
                await _deny(send, scope["path"], exc)
            return
        await self.app(scope, receive, send)


def _bearer(scope: Scope) -> str:
    """The token of the scope's ``Authorization: Bearer`` header.

    Raises
    ------
    AuthenticationError
        No such header, another scheme, or an empty token (code ``token_missing``).
    """
    for name, value in scope.get("headers", []):
        if name == b"authorization":
            scheme, _, token = bytes(value).decode("latin-1").partition(" ")
            if scheme.lower() == "bearer" and token.strip():
                return token.strip()
            break
    raise AuthenticationError("a bearer access token is required", code="token_missing")


async def _close_websocket(receive: Receive, send: Send) -> None:
    """Refuse a WebSocket handshake: take its ``websocket.connect``, answer a close.

    A close before ``websocket.accept`` makes the server refuse the handshake (ASGI: HTTP 403
    unless it can pass the close code on).
    """
    message = await receive()
    if message["type"] != "websocket.connect":
        return  # the client went away already
    await send({"type": "websocket.close", "code": WS_CLOSE_UNAUTHORIZED})


async def _deny(send: Send, path: str, exc: AuthenticationError) -> None:
    """Answer 401 with problem JSON and a ``WWW-Authenticate: Bearer`` challenge."""
    body: dict[str, Any] = {
        "type": TYPE_PREFIX + exc.slug,
        "title": exc.title,
        "status": 401,
        "detail": exc.detail,
        "instance": path,
        **exc.extra,
    }
    payload = json.dumps(body).encode()
    await send(
        {
            "type": "http.response.start",
            "status": 401,
            "headers": [
                (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                (b"content-length", str(len(payload)).encode()),
                (b"www-authenticate", b'Bearer realm="telemed"'),
            ],
        }
    )
    await send({"type": "http.response.body", "body": payload})
