"""Authentication at the door: a pure ASGI middleware.

Every HTTP request and every WebSocket handshake outside the service's public paths must
carry a valid ``Authorization: Bearer`` access token, checked (signature, issuer, audience,
expiry) before routing and before the body is read or validated. Otherwise an HTTP request
is answered 401 with problem JSON, and a WebSocket is closed with code
:data:`WS_CLOSE_UNAUTHORIZED` before it is accepted (the application never sees it). The
verified :class:`~shared.security.tokens.Claims` are left in ``scope["state"]["claims"]``;
the route dependencies then load the account and check that it is still active.

A token that names its sign-in (claim :data:`SESSION_CLAIM`: the refresh token family, set
by the admin service) is refused as soon as that sign-in has ended (logout, reuse
detection, deactivation, automatic logoff), checked against the records database that the
services share (:func:`shared.db.access.sign_in_is_live`), so an ended sign-in's access
tokens do not live on for their remaining lifetime in any service.
"""

from __future__ import annotations

import base64
import binascii
import json
import uuid
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from sqlalchemy.ext.asyncio import AsyncSession, async_sessionmaker
from starlette.types import ASGIApp, Receive, Scope, Send

from shared.api.problems import PROBLEM_MEDIA_TYPE, TYPE_PREFIX
from shared.db.access import sign_in_is_live
from shared.errors import AuthenticationError
from shared.security.tokens import Claims, verify_access_token

#: WebSocket close code for a missing or bad token (the private 4000 range, 4000 + HTTP 401).
WS_CLOSE_UNAUTHORIZED = 4401
#: The access token claim naming its sign-in (the refresh token family id).
SESSION_CLAIM = "sid"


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
    sessions : async_sessionmaker of AsyncSession, optional
        Sessions on the records database, to check that a token's sign-in goes on; by
        default the running service's (``app.state.ctx.sessions``, set in its lifespan).

    Notes
    -----
    Every HTTP and WebSocket scope gets a fresh ``scope["state"]["request_id"]``; other
    scopes (``lifespan``) pass through untouched. A verified token's sign-in id, if it
    names one, is left in ``scope["state"]["session_id"]``.
    """

    def __init__(
        self,
        app: ASGIApp,
        verify_key: Ed25519PublicKey,
        public_paths: frozenset[str],
        sessions: async_sessionmaker[AsyncSession] | None = None,
    ) -> None:
        self.app = app
        self.verify_key = verify_key
        self.public_paths = public_paths
        self.sessions = sessions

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
            token = _bearer(scope)
            claims = verify_access_token(self.verify_key, token)
            session_id = session_of(token)
            if session_id is not None:
                await self._check_sign_in(scope, claims, session_id)
            state["claims"], state["session_id"] = claims, session_id
        except AuthenticationError as exc:
            if kind == "websocket":
                await _close_websocket(receive, send)
            else:
                await _deny(send, scope["path"], exc)
            return
        await self.app(scope, receive, send)

    async def _check_sign_in(self, scope: Scope, claims: Claims, session_id: uuid.UUID) -> None:
        """Refuse a token whose sign-in has ended (revoked or expired).

        Raises
        ------
        AuthenticationError
            The sign-in has ended (code ``session_ended``), or no database is at hand to
            tell (fail closed).
        """
        sessions = self.sessions
        if sessions is None:
            ctx = getattr(getattr(scope.get("app"), "state", None), "ctx", None)
            sessions = getattr(ctx, "sessions", None)
        if sessions is None:
            raise AuthenticationError("the sign-in cannot be checked", code="session_ended")
        async with sessions() as db:
            live = await sign_in_is_live(db, session_id, claims.subject_id)
        if not live:
            raise AuthenticationError("the sign-in has ended", code="session_ended")


def session_of(token: str) -> uuid.UUID | None:
    """The sign-in id (:data:`SESSION_CLAIM`) of an access token already verified.

    The signature covers these payload bytes, so reading them again is safe.

    Raises
    ------
    AuthenticationError
        The claim is there but is not a UUID (code ``token_invalid``).
    """
    try:
        segment = token.split(".")[1]
        payload = json.loads(base64.urlsafe_b64decode(segment + "=" * (-len(segment) % 4)))
    except (IndexError, ValueError, binascii.Error) as exc:
        raise AuthenticationError("access token is not valid", code="token_invalid") from exc
    raw = payload.get(SESSION_CLAIM) if isinstance(payload, dict) else None
    if raw is None:
        return None
    try:
        return uuid.UUID(str(raw))
    except ValueError as exc:
        raise AuthenticationError("access token is not valid", code="token_invalid") from exc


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
