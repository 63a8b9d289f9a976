"""Sign-in failures: no oracle, no lockout as a weapon (issue 13).

Every failed password sign-in (unknown user, wrong password, deactivated or locked
account) answers the same bytes after the same work (one password verification). Failures
are throttled per client address, with a back-off after the fifth in a row, instead of a
hard account lock that any anonymous caller could trigger; the account lock stays for a
sustained attack from many addresses, and raises an alert (a WARNING log line naming no
person's data).
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from datetime import timedelta
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from sqlalchemy import update

from admin.config import AdminSettings
from shared.db import User, utcnow
from shared.db.engine import make_engine, make_sessionmaker
from tests.admin.world import World, ok
from tests.conftest import TEST_PASSWORD

WRONG = "wrong-password-here"
#: The account lock threshold these tests run with (consecutive wrong passwords, any address).
LOCK_AFTER = 10


@pytest.fixture
def settings(settings: AdminSettings) -> AdminSettings:
    return settings.model_copy(update={"sign_in_lock_failures": LOCK_AFTER})


@asynccontextmanager
async def from_address(app: FastAPI, address: str) -> AsyncIterator[httpx.AsyncClient]:
    transport = httpx.ASGITransport(app=app, client=(address, 40000))
    async with httpx.AsyncClient(transport=transport, base_url="http://admin.test") as c:
        yield c


async def sign_in(c: httpx.AsyncClient, username: str, password: str) -> httpx.Response:
    return await c.post(
        "/auth/token", data={"grant_type": "password", "username": username, "password": password}
    )


async def _set_user(settings: AdminSettings, username: str, **values: Any) -> None:
    engine = make_engine(settings.resolved_database_url)
    try:
        async with make_sessionmaker(engine)() as db:
            await db.execute(update(User).where(User.username == username).values(**values))
            await db.commit()
    finally:
        await engine.dispose()


async def _failures(app: FastAPI, world: World, settings: AdminSettings) -> dict[str, Any]:
    """One failed sign-in of each kind, each from its own address."""
    await ok(
        await httpx.AsyncClient(
            transport=httpx.ASGITransport(app=app), base_url="http://admin.test"
        ).patch(f"/users/{world['doc3']}", headers=world.headers["admin"], json={"active": False})
    )
    await _set_user(settings, "nurse2", locked_until=utcnow() + timedelta(minutes=10))
    cases = {
        "unknown user": ("nobody", WRONG),
        "wrong password": ("doc1", WRONG),
        "deactivated": ("doc3", TEST_PASSWORD),
        "locked, right password": ("nurse2", TEST_PASSWORD),
        "locked, wrong password": ("nurse2", WRONG),
    }
    answers = {}
    for k, (name, (username, password)) in enumerate(cases.items()):
        async with from_address(app, f"10.0.1.{k + 1}") as c:
            answers[name] = await sign_in(c, username, password)
    return answers


async def test_every_sign_in_failure_answers_the_same_bytes(
    app: FastAPI, world: World, settings: AdminSettings
) -> None:
    answers = await _failures(app, world, settings)
    first = answers["unknown user"]
    assert first.status_code == 400 and first.json()["error"] == "invalid_grant"
    for name, r in answers.items():
        assert (r.status_code, r.content) == (first.status_code, first.content), name
        assert dict(r.headers) == dict(first.headers), name


async def test_every_sign_in_failure_verifies_a_password_once(
    app: FastAPI, world: World, settings: AdminSettings, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Equal work for every kind of failure, so equal timing (no early answer when locked)."""
    passwords = app.state.ctx.passwords
    calls: list[str | None] = []
    real: Callable[..., Any] = passwords.verify_async

    async def counting(stored_hash: str | None, secret: str) -> bool:
        calls.append(stored_hash)
        return bool(await real(stored_hash, secret))

    monkeypatch.setattr(passwords, "verify_async", counting)
    answers = await _failures(app, world, settings)
    assert len(calls) == len(answers), calls


async def test_five_failures_from_one_address_do_not_lock_the_account(
    app: FastAPI, world: World
) -> None:
    async with from_address(app, "10.0.2.1") as attacker:
        for _ in range(5):
            assert (await sign_in(attacker, "nurse2", WRONG)).status_code == 400
    async with from_address(app, "10.0.2.2") as nurse:
        await ok(await sign_in(nurse, "nurse2", TEST_PASSWORD))


async def test_an_address_backs_off_after_its_fifth_failure(app: FastAPI, world: World) -> None:
    now = [1000.0]
    throttle = getattr(app.state, "sign_in_throttle", None)  # the per-address counts
    if throttle is not None:
        throttle.clock = lambda: now[0]  # virtual time: no sleeping through back-offs
    async with from_address(app, "10.0.3.1") as c:
        for _ in range(5):
            assert (await sign_in(c, "nurse2", WRONG)).status_code == 400
        # Backed off: refused without looking at the credentials, the same for any username.
        held = await sign_in(c, "nurse2", TEST_PASSWORD)
        other = await sign_in(c, "nobody", WRONG)
        assert held.status_code == 429, held.text
        assert (other.status_code, other.content) == (held.status_code, held.content)
        first_wait = int(held.headers["retry-after"])
        assert first_wait >= 1
        now[0] += first_wait
        # The next failure doubles the back-off.
        assert (await sign_in(c, "nurse2", WRONG)).status_code == 400
        again = await sign_in(c, "nurse2", TEST_PASSWORD)
        assert again.status_code == 429
        assert int(again.headers["retry-after"]) == 2 * first_wait
        now[0] += 2 * first_wait
        await ok(await sign_in(c, "nurse2", TEST_PASSWORD))
        # A success from the address starts its count again.
        for _ in range(4):
            assert (await sign_in(c, "nurse2", WRONG)).status_code == 400
        await ok(await sign_in(c, "nurse2", TEST_PASSWORD))
    # Other addresses were never held.
    async with from_address(app, "10.0.3.2") as c:
        await ok(await sign_in(c, "nurse2", TEST_PASSWORD))


async def test_a_sustained_attack_locks_the_account_and_alerts(
    app: FastAPI,
    client: httpx.AsyncClient,
    world: World,
    caplog: pytest.LogCaptureFixture,
) -> None:
    caplog.set_level(logging.INFO)
    for k in range(LOCK_AFTER):
        async with from_address(app, f"10.0.4.{k + 1}") as c:
            assert (await sign_in(c, "nurse2", WRONG)).status_code == 400
    async with from_address(app, "10.0.5.1") as c:
        locked = await sign_in(c, "nurse2", TEST_PASSWORD)
        unknown = await sign_in(c, "nobody", WRONG)
    assert locked.status_code == 400
    assert (locked.status_code, locked.content) == (unknown.status_code, unknown.content)
    alerts = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert any(world["nurse2"] in r.getMessage() for r in alerts), caplog.text
    for record in caplog.records:
        assert "nurse2" not in record.getMessage() and WRONG not in record.getMessage()
    # An admin setting a new password unlocks the account.
    await ok(
        await client.patch(
            f"/users/{world['nurse2']}",
            headers=world.headers["admin"],
            json={"password": "a-brand-new-password"},
        )
    )
    async with from_address(app, "10.0.5.2") as c:
        await ok(await sign_in(c, "nurse2", "a-brand-new-password"))
