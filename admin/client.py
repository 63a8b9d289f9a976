"""A small client of the admin API for the CLI and the demo.

With ``url`` it talks HTTPS to a running service; without, it runs the service in-process
(same code, same rules, same audit trail) over an ASGI transport against the workdir's
database. Errors come back as :class:`ApiError` carrying the problem's ``detail``.
"""

from __future__ import annotations

import ssl
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx

from admin.app import create_app
from admin.config import AdminSettings
from shared.errors import TelemedError


class ApiError(TelemedError):
    """The admin API refused a request."""


class AdminClient:
    def __init__(self, http: httpx.AsyncClient) -> None:
        self.http = http

    async def login(self, username: str, password: str) -> None:
        resp = await self.http.post(
            "/auth/token",
            data={"grant_type": "password", "username": username, "password": password},
        )
        body = self._check(resp)
        self.http.headers["Authorization"] = f"Bearer {body['access_token']}"

    async def call(self, method: str, path: str, **kwargs: Any) -> Any:
        return self._check(await self.http.request(method, path, **kwargs))

    @staticmethod
    def _check(resp: httpx.Response) -> Any:
        if resp.status_code >= 400:
            try:
                problem = resp.json()
                detail = problem.get("detail") or problem.get("title")
                errors = problem.get("errors") or []
                if errors:
                    detail += (
                        " (" + "; ".join(f"{e['field']}: {e['message']}" for e in errors) + ")"
                    )
            except ValueError:
                detail = resp.text[:200]
            raise ApiError(f"HTTP {resp.status_code}: {detail}")
        return resp.json() if resp.content else None


@asynccontextmanager
async def connect(
    workdir: Path, url: str | None = None, ca_file: Path | None = None
) -> AsyncIterator[AdminClient]:
    """An :class:`AdminClient` on ``url``, or on the in-process service of ``workdir``."""
    if url:
        verify: Any = ssl.create_default_context(cafile=str(ca_file)) if ca_file else True
        async with httpx.AsyncClient(base_url=url, verify=verify, timeout=30) as http:
            yield AdminClient(http)
        return
    app = create_app(AdminSettings(workdir=workdir))
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
        async with httpx.AsyncClient(transport=transport, base_url="http://admin.local") as http:
            yield AdminClient(http)
