"""The expiries the README promises, each checked on rows backdated in the database:
break-glass lasts one hour, a sign-in at most 12 hours however often it is refreshed, and an
account lockout ends by itself."""

from __future__ import annotations

import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from datetime import timedelta
from typing import Any

import httpx
from sqlalchemy import select, update
from sqlalchemy.ext.asyncio import AsyncSession

from admin.config import AdminSettings
from shared.db import BreakGlassGrant, RefreshToken, User, utcnow
from shared.db.engine import make_engine, make_sessionmaker
from tests.admin.world import World, ok
from tests.conftest import TEST_PASSWORD, login

REASON = "patient collapsed, treating physician unreachable"


@asynccontextmanager
async def _db(settings: AdminSettings) -> AsyncIterator[AsyncSession]:
    engine = make_engine(settings.resolved_database_url)
    try:
        async with make_sessionmaker(engine)() as db:
            yield db
    finally:
        await engine.dispose()


async def _set(settings: AdminSettings, statement: Any) -> None:
    async with _db(settings) as db:
        await db.execute(statement)
        await db.commit()


def test_the_defaults_are_the_readmes() -> None:
    fields = AdminSettings.model_fields
    assert fields["break_glass_ttl_s"].default == 3600
    assert fields["refresh_absolute_s"].default == 12 * 3600
    assert fields["sign_in_lockout_s"].default == 900


async def test_break_glass_lasts_its_hour(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    assert settings.break_glass_ttl_s == 3600
    doc2, p1 = world.headers["doc2"], world["p1"]
    await ok(
        await client.post(f"/patients/{p1}/break-glass", headers=doc2, json={"reason": REASON}),
        201,
    )
    async with _db(settings) as db:
        grant = (await db.scalars(select(BreakGlassGrant))).one()
    assert grant.expires_at - grant.granted_at == timedelta(hours=1)
    # a minute before the end: still open
    await _set(settings, update(BreakGlassGrant).values(expires_at=utcnow() + timedelta(minutes=1)))
    await ok(await client.get(f"/patients/{p1}", headers=doc2))
    # the hour is over: closed, on every route it opened
    await _set(settings, update(BreakGlassGrant).values(expires_at=utcnow() - timedelta(seconds=1)))
    assert (await client.get(f"/patients/{p1}", headers=doc2)).status_code == 403
    assert (await client.get(f"/patients/{p1}/visits", headers=doc2)).status_code == 403
    assert (await client.get(f"/visits/{world['v1']}", headers=doc2)).status_code == 403


async def test_a_sign_in_lasts_12_hours_however_often_refreshed(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    assert settings.refresh_absolute_s == 12 * 3600
    mine = RefreshToken.subject_id == uuid.UUID(world["nurse1"])
    async with _db(settings) as db:
        before = set((await db.scalars(select(RefreshToken.id).where(mine))).all())
    first = await login(client, "nurse1")
    mine = mine & RefreshToken.id.not_in(before)  # this sign-in's tokens
    async with _db(settings) as db:
        row = (await db.scalars(select(RefreshToken).where(mine))).one()
    absolute = row.absolute_expires_at
    assert absolute - row.issued_at == timedelta(hours=12)
    # a refresh rotates the token but does not move the sign-in's end
    second = await ok(
        await client.post("/auth/refresh", json={"refresh_token": first["refresh_token"]})
    )
    async with _db(settings) as db:
        rows = (
            await db.scalars(select(RefreshToken).where(mine).order_by(RefreshToken.issued_at))
        ).all()
    assert len(rows) == 2 and {r.absolute_expires_at for r in rows} == {absolute}
    assert rows[1].idle_expires_at <= absolute
    # 12 hours on: refused even though the idle limit is far off
    await _set(
        settings,
        update(RefreshToken)
        .where(mine)
        .values(
            absolute_expires_at=utcnow() - timedelta(seconds=1),
            idle_expires_at=utcnow() + timedelta(hours=1),
        ),
    )
    r = await client.post("/auth/refresh", json={"refresh_token": second["refresh_token"]})
    assert r.status_code == 400 and "automatic logoff" in r.json()["detail"]


async def _sign_in(client: httpx.AsyncClient, username: str) -> httpx.Response:
    return await client.post(
        "/auth/token",
        data={"grant_type": "password", "username": username, "password": TEST_PASSWORD},
    )


async def test_a_lockout_ends_by_itself(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    who = User.id == uuid.UUID(world["nurse2"])
    # locked (a row as count_failure leaves it): the right password is refused
    lock = update(User).where(who)
    await _set(settings, lock.values(locked_until=utcnow() + timedelta(minutes=5)))
    assert (await _sign_in(client, "nurse2")).status_code == 400
    # the lockout's end has passed: the right password signs in and clears it
    await _set(settings, lock.values(locked_until=utcnow() - timedelta(seconds=1)))
    await ok(await _sign_in(client, "nurse2"))
    async with _db(settings) as db:
        user = (await db.scalars(select(User).where(who))).one()
    assert user.locked_until is None and user.failed_sign_ins == 0
