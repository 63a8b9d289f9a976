"""Authentication at the door: a pure ASGI middleware.

Every request outside :data:`PUBLIC_PATHS` must carry a valid ``Authorization: Bearer``
access token, checked (signature, issuer, audience, expiry) before routing and before the
body is read or validated; otherwise it is answered 401 with problem JSON. The verified
:class:`~shared.security.tokens.Claims` are left in ``scope["state"]["claims"]``; the route
dependencies then load the account and check that it is still active.
"""

from __future__ import annotations

import json
import uuid
from typing import Any

from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
from starlette.types import ASGIApp, Receive, Scope, Send

from admin.problems import PROBLEM_MEDIA_TYPE, TYPE_PREFIX
from shared.errors import AuthenticationError
from shared.security.tokens import verify_access_token

PUBLIC_PATHS = frozenset(
    {"/health", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/auth/token", "/auth/refresh"}
)


class BearerAuthMiddleware:
    """Refuse unauthenticated requests to non-public paths with 401."""

    def __init__(self, app: ASGIApp, verify_key: Ed25519PublicKey) -> None:
        self.app = app
        self.verify_key = verify_key

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        state = scope.setdefault("state", {})
        state["request_id"] = uuid.uuid4().hex
        if scope["path"] in PUBLIC_PATHS:
            await self.app(scope, receive, send)
            return
        try:
            state["claims"] = verify_access_token(self.verify_key, _bearer(scope))
        except AuthenticationError as exc:
            await _deny(send, scope["path"], exc)
            return
        await self.app(scope, receive, send)


def _bearer(scope: Scope) -> str:
    for name, value in scope.get("headers", []):
        if name == b"authorization":
            scheme, _, token = bytes(value).decode("latin-1").partition(" ")
            if scheme.lower() == "bearer" and token.strip():
                return token.strip()
            break
    raise AuthenticationError("a bearer access token is required", code="token_missing")


async def _deny(send: Send, path: str, exc: AuthenticationError) -> None:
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
