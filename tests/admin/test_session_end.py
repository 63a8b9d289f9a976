"""Ending a sign-in ends its access tokens at once, in both services (issue 13).

Access tokens live 300 s; without a check against the sign-in they kept working after
logout and after reuse detection revoked the sign-in. Each token names its sign-in (the
refresh family); the door (:class:`shared.api.authn.BearerAuthMiddleware`, used by the
admin service and the file server alike) refuses a token whose sign-in has ended.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI

from admin.config import AdminSettings
from file_server.app import create_app as create_file_server
from file_server.config import FileServerSettings
from shared.security.keys import Keyring
from tests.admin.world import World, ok
from tests.conftest import bearer, login


@pytest.fixture
async def file_server(
    settings: AdminSettings, keys: Keyring, db_url: str, tmp_path: Path
) -> AsyncIterator[httpx.AsyncClient]:
    """The file server on the admin service's database and keys."""
    fs_settings = FileServerSettings(
        workdir=settings.workdir,
        database_url=db_url,
        tls=False,
        storage_url=str(tmp_path / "storage"),
        admin_url="http://admin.test",
    )
    app: FastAPI = create_file_server(fs_settings, keys)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app, client=("127.0.0.1", 50001))
        async with httpx.AsyncClient(transport=transport, base_url="http://fs.test") as c:
            yield c


async def _logout(client: httpx.AsyncClient, tokens: dict[str, str]) -> None:
    r = await client.post(
        "/auth/logout",
        headers=bearer(tokens["access_token"]),
        json={"refresh_token": tokens["refresh_token"]},
    )
    assert r.status_code == 204, r.text


async def test_logout_ends_the_access_token_at_once(
    client: httpx.AsyncClient, world: World
) -> None:
    tokens = await login(client, "doc1")
    other = await login(client, "doc1")  # a second sign-in of the same account
    h = bearer(tokens["access_token"])
    await ok(await client.get("/auth/me", headers=h))
    await _logout(client, tokens)
    r = await client.get("/auth/me", headers=h)
    assert r.status_code == 401, r.text
    assert r.headers["www-authenticate"].startswith("Bearer")
    # Only that sign-in ended.
    await ok(await client.get("/auth/me", headers=bearer(other["access_token"])))


async def test_reuse_detection_ends_every_access_token_of_the_sign_in(
    client: httpx.AsyncClient, world: World
) -> None:
    first = await login(client, "nurse1")
    second = await ok(
        await client.post("/auth/refresh", json={"refresh_token": first["refresh_token"]})
    )
    for pair in (first, second):
        await ok(await client.get("/auth/me", headers=bearer(pair["access_token"])))
    replay = await client.post("/auth/refresh", json={"refresh_token": first["refresh_token"]})
    assert replay.status_code == 400
    for pair in (first, second):
        r = await client.get("/auth/me", headers=bearer(pair["access_token"]))
        assert r.status_code == 401, r.text


async def test_file_server_refuses_an_ended_sign_in(
    client: httpx.AsyncClient, world: World, file_server: httpx.AsyncClient
) -> None:
    tokens = await login(client, "doc1")
    h = bearer(tokens["access_token"])
    await ok(await file_server.get(f"/visits/{world['v1']}", headers=h))
    await _logout(client, tokens)
    r = await file_server.get(f"/visits/{world['v1']}", headers=h)
    assert r.status_code == 401, r.text


async def test_robot_sign_in_ends_too(client: httpx.AsyncClient, world: World) -> None:
    tok = await ok(
        await client.post(
            "/auth/token",
            data={
                "grant_type": "client_credentials",
                "client_id": "ROBOT1",
                "client_secret": world.robot_secrets["robot1"],
            },
        )
    )
    h = bearer(tok["access_token"])
    await ok(await client.get(f"/robots/{world['robot1']}/agenda", headers=h))
    await _logout(client, tok)
    assert (await client.get(f"/robots/{world['robot1']}/agenda", headers=h)).status_code == 401
