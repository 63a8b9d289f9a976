"""The viewer's door: only the physician's own browser tab gets in.

The viewer listens on 127.0.0.1, where every local user and every page the browser has open
can reach it. :class:`LocalGuard` (pure ASGI middleware) lets a request through only when

1. its ``Host`` is exactly ``127.0.0.1:PORT`` (a DNS-rebinding page sends its own name);
2. it carries the viewer's cookie, which only the one-time token sets: ``GET /?token=T``
   with the token ``telemed physician view`` printed (compared in constant time, spent at
   first use) answers ``303`` to ``/`` with ``Set-Cookie: telemed_viewer=S; HttpOnly;
   SameSite=Strict; Path=/`` where ``S`` is a second random secret that never appears in a
   URL (so the spent link in the history or the browser's command line opens nothing);
3. it comes from the viewer's own pages: ``Sec-Fetch-Site`` (sent by browsers) is
   ``same-origin`` or ``none`` (typed or opened by the CLI), and a request that changes
   something (any method but GET and HEAD) names the origin ``http://127.0.0.1:PORT``
   (another port of 127.0.0.1 is the same *site*, so SameSite alone would not stop it).

WebSocket connections are refused (the viewer has none). Refusals are RFC 9457 problem
JSON (421 wrong host, 401 no cookie, 403 cross-origin or a wrong/spent token). Every
answer carries a strict Content-Security-Policy (nothing from elsewhere, no inline
script), ``X-Frame-Options: DENY``, ``Referrer-Policy: no-referrer`` and
``X-Content-Type-Options: nosniff``; API answers are ``Cache-Control: no-store``.
"""

from __future__ import annotations

import hmac
import json
import secrets
from collections.abc import Awaitable, Callable, MutableMapping
from http.cookies import SimpleCookie
from typing import Any
from urllib.parse import parse_qs

#: The cookie the one-time token sets.
COOKIE_NAME = "telemed_viewer"
#: What the page may load and connect to: itself only (blob: for decoded frames).
CONTENT_SECURITY_POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; img-src 'self' blob: data:; "
    "media-src 'self' blob: mediastream:; connect-src 'self'; base-uri 'none'; "
    "form-action 'self'; frame-ancestors 'none'"
)
_SAFE_METHODS = frozenset({"GET", "HEAD"})
_PROBLEM_PREFIX = "urn:telemed:problem:"

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]


def _headers(scope: Scope) -> dict[str, str]:
    out: dict[str, str] = {}
    for key, value in scope.get("headers") or []:
        name = key.decode("latin-1").lower()
        out[name] = value.decode("latin-1") if name not in out else out[name]
    return out


def _cookie(header: str | None) -> str | None:
    if not header:
        return None
    jar: SimpleCookie = SimpleCookie()
    try:
        jar.load(header)
    except Exception:  # noqa: BLE001 - a malformed cookie header is no cookie
        return None
    morsel = jar.get(COOKIE_NAME)
    return None if morsel is None else morsel.value


class LocalGuard:
    """ASGI middleware admitting only the physician's browser tab (see the module docstring).

    Parameters
    ----------
    app : ASGI app
        The viewer.
    port : int
        The port the viewer listens on (127.0.0.1).
    token : str
        The one-time token of the printed URL.
    """

    def __init__(self, app: ASGIApp, *, port: int, token: str) -> None:
        self.app = app
        self.host = f"127.0.0.1:{port}"
        self.origin = f"http://{self.host}"
        self._token: str | None = token
        self._secret = secrets.token_urlsafe(32)

    @property
    def token_spent(self) -> bool:
        """Whether the one-time token has been used."""
        return self._token is None

    def _take_token(self, offered: str) -> bool:
        token = self._token
        if token is None or not hmac.compare_digest(offered.encode(), token.encode()):
            return False
        self._token = None
        return True

    def _has_cookie(self, headers: dict[str, str]) -> bool:
        value = _cookie(headers.get("cookie"))
        return value is not None and hmac.compare_digest(value.encode(), self._secret.encode())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "websocket":  # the viewer has none: refused before accepting
            await send({"type": "websocket.close", "code": 1008})
            return
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = _headers(scope)
        path = str(scope.get("path") or "/")
        method = str(scope.get("method") or "GET").upper()
        if headers.get("host") != self.host:
            await self._refuse(send, 421, "misdirected-request", "Misdirected request",
                               f"this viewer answers only to http://{self.host}")  # fmt: skip
            return
        fetch_site = headers.get("sec-fetch-site")
        if fetch_site is not None and fetch_site not in ("same-origin", "none"):
            await self._refuse(send, 403, "forbidden", "Forbidden",
                               "only the viewer's own pages may use it")  # fmt: skip
            return
        if method not in _SAFE_METHODS and headers.get("origin") != self.origin:
            await self._refuse(send, 403, "forbidden", "Forbidden",
                               "changes are accepted from the viewer's own pages only")  # fmt: skip
            return
        query = parse_qs(scope.get("query_string", b"").decode("latin-1"))
        offered = query.get("token")
        if path == "/" and offered is not None:
            if self._has_cookie(headers) or self._take_token(offered[0]):
                await self._enter(send)
                return
            await self._refuse(send, 403, "forbidden", "Forbidden",
                               "this viewer link was used already or is not this viewer's: "
                               "run `telemed physician view` again")  # fmt: skip
            return
        if not self._has_cookie(headers):
            await self._refuse(send, 401, "unauthorized", "Unauthorized",
                               "open the link `telemed physician view` printed")  # fmt: skip
            return
        no_store = path.startswith("/api/")

        async def send_with_headers(message: Message) -> None:
            if message["type"] == "http.response.start":
                extra = list(message.get("headers") or [])
                extra.extend(_security_headers(no_store))
                message["headers"] = extra
            await send(message)

        await self.app(scope, receive, send_with_headers)

    async def _enter(self, send: Send) -> None:
        cookie = f"{COOKIE_NAME}={self._secret}; HttpOnly; SameSite=Strict; Path=/"
        await send({"type": "http.response.start", "status": 303, "headers": [
            (b"location", b"/"), (b"set-cookie", cookie.encode("latin-1")),
            (b"content-length", b"0"), *_security_headers(True)]})  # fmt: skip
        await send({"type": "http.response.body", "body": b""})

    async def _refuse(self, send: Send, status: int, slug: str, title: str, detail: str) -> None:
        body = json.dumps({"type": _PROBLEM_PREFIX + slug, "title": title, "status": status,
                           "detail": detail}).encode()  # fmt: skip
        await send({"type": "http.response.start", "status": status, "headers": [
            (b"content-type", b"application/problem+json"),
            (b"content-length", str(len(body)).encode()), *_security_headers(True)]})  # fmt: skip
        await send({"type": "http.response.body", "body": body})


def _security_headers(no_store: bool) -> list[tuple[bytes, bytes]]:
    out = [
        (b"content-security-policy", CONTENT_SECURITY_POLICY.encode()),
        (b"x-frame-options", b"DENY"),
        (b"x-content-type-options", b"nosniff"),
        (b"referrer-policy", b"no-referrer"),
        (b"cross-origin-resource-policy", b"same-origin"),
    ]
    if no_store:
        out.append((b"cache-control", b"no-store"))
    return out
