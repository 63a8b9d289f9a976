"""Sign-in: tokens, refresh rotation and reuse detection, logoff, deactivation."""

from __future__ import annotations

from datetime import timedelta
from typing import Any

import httpx
from fastapi import FastAPI
from sqlalchemy import update

from admin.config import AdminSettings
from shared.db import RefreshToken, utcnow
from shared.db.engine import make_engine, make_sessionmaker
from tests.admin.world import World, ok
from tests.conftest import TEST_PASSWORD, bearer, login


async def test_password_grant_returns_short_lived_tokens(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    tokens = await login(client, "doc1")
    assert tokens["token_type"] == "bearer"
    assert tokens["expires_in"] == settings.access_token_ttl_s == 300
    assert tokens["refresh_expires_in"] == settings.refresh_idle_s
    me = await ok(await client.get("/auth/me", headers=bearer(tokens["access_token"])))
    assert me == {"kind": "user", "id": world["doc1"], "role": "physician"}


async def test_wrong_password_and_unknown_user_look_the_same(
    client: httpx.AsyncClient, world: World
) -> None:
    bad = [
        await client.post(
            "/auth/token",
            data={"grant_type": "password", "username": u, "password": "wrong-password-here"},
        )
        for u in ("doc1", "nobody")
    ]
    assert [r.status_code for r in bad] == [400, 400]
    assert bad[0].json()["detail"] == bad[1].json()["detail"]
    assert bad[0].json()["error"] == "invalid_grant"


async def test_robot_signs_in_with_client_credentials(
    client: httpx.AsyncClient, world: World
) -> None:
    r = await client.post(
        "/auth/token",
        data={"grant_type": "client_credentials", "client_id": "ROBOT1", "client_secret": "nope"},
    )
    assert r.status_code == 401 and r.json()["error"] == "invalid_client"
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
    me = await ok(await client.get("/auth/me", headers=bearer(tok["access_token"])))
    assert me["kind"] == "robot" and me["role"] == "robot"


async def test_refresh_rotates_and_reuse_ends_the_sign_in(
    client: httpx.AsyncClient, world: World
) -> None:
    first = await login(client, "nurse1")
    second = await ok(
        await client.post("/auth/refresh", json={"refresh_token": first["refresh_token"]})
    )
    assert second["refresh_token"] != first["refresh_token"]
    # The old token again: treated as stolen, the whole sign-in is revoked.
    replay = await client.post("/auth/refresh", json={"refresh_token": first["refresh_token"]})
    assert replay.status_code == 400 and "already used" in replay.json()["detail"]
    after = await client.post("/auth/refresh", json={"refresh_token": second["refresh_token"]})
    assert after.status_code == 400
    # The form grant works the same way.
    third = await login(client, "nurse1")
    via_form = await client.post(
        "/auth/token", data={"grant_type": "refresh_token", "refresh_token": third["refresh_token"]}
    )
    assert via_form.status_code == 200


async def test_idle_sign_in_is_logged_off(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    tokens = await login(client, "doc2")
    engine = make_engine(settings.resolved_database_url)
    try:
        async with make_sessionmaker(engine)() as db:
            await db.execute(
                update(RefreshToken).values(idle_expires_at=utcnow() - timedelta(seconds=1))
            )
            await db.commit()
    finally:
        await engine.dispose()
    r = await client.post("/auth/refresh", json={"refresh_token": tokens["refresh_token"]})
    assert r.status_code == 400 and "automatic logoff" in r.json()["detail"]


async def test_logout_revokes_refresh(client: httpx.AsyncClient, world: World) -> None:
    tokens = await login(client, "doc1")
    h = bearer(tokens["access_token"])
    r = await client.post(
        "/auth/logout", headers=h, json={"refresh_token": tokens["refresh_token"]}
    )
    assert r.status_code == 204
    r = await client.post("/auth/refresh", json={"refresh_token": tokens["refresh_token"]})
    assert r.status_code == 400


async def test_deactivation_takes_effect_immediately(
    client: httpx.AsyncClient, world: World
) -> None:
    tokens = await login(client, "doc2")
    h = bearer(tokens["access_token"])
    await ok(await client.get("/auth/me", headers=h))
    await ok(
        await client.patch(
            f"/users/{world['doc2']}", headers=world.headers["admin"], json={"active": False}
        )
    )
    assert (await client.get("/auth/me", headers=h)).status_code == 401
    r = await client.post("/auth/refresh", json={"refresh_token": tokens["refresh_token"]})
    assert r.status_code == 400
    r = await client.post(
        "/auth/token",
        data={"grant_type": "password", "username": "doc2", "password": TEST_PASSWORD},
    )
    assert r.status_code == 400


async def test_deactivated_robot_is_locked_out(client: httpx.AsyncClient, world: World) -> None:
    h = world.headers["robot2"]
    await ok(await client.get(f"/robots/{world['robot2']}/agenda", headers=h))
    await ok(
        await client.patch(
            f"/robots/{world['robot2']}", headers=world.headers["admin"], json={"active": False}
        )
    )
    assert (await client.get(f"/robots/{world['robot2']}/agenda", headers=h)).status_code == 401


async def test_admin_cannot_lock_themselves_out(client: httpx.AsyncClient, world: World) -> None:
    r = await client.patch(
        f"/users/{world['admin']}", headers=world.headers["admin"], json={"active": False}
    )
    assert r.status_code == 422


async def test_repeated_wrong_passwords_hold_the_address_not_the_account(
    app: FastAPI, client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    """(Issue 13: a hard lock after five failures let anyone lock any account; the address
    is held back instead, and the account lock is for sustained attacks, see
    test_sign_in_throttle.py.)"""

    def attempt(password: str) -> Any:
        return client.post(
            "/auth/token",
            data={"grant_type": "password", "username": "nurse2", "password": password},
        )

    for _ in range(settings.sign_in_max_failures):
        r = await attempt("wrong-password-here")
        assert r.status_code == 400 and "wrong username" in r.json()["detail"]
    held = await attempt(TEST_PASSWORD)  # even the right password, for now, from here
    assert held.status_code == 429 and int(held.headers["retry-after"]) >= 1
    transport = httpx.ASGITransport(app=app, client=("10.9.9.9", 50000))
    async with httpx.AsyncClient(transport=transport, base_url="http://admin.test") as other:
        await login(other, "nurse2")


async def test_a_success_resets_the_failure_count(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    for _ in range(3):
        for _ in range(settings.sign_in_max_failures - 1):
            await client.post(
                "/auth/token",
                data={"grant_type": "password", "username": "nurse2", "password": "nope-nope"},
            )
        await login(client, "nurse2")
