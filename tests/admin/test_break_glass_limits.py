"""Break-glass grants: a real reason, a few per physician an hour, flagged (issue 13).

A ten-character reason of one repeated letter was accepted and grants could follow one
another without end. Now a reason needs a few distinct words, a physician gets at most
``break_glass_max_grants`` grants in ``break_glass_window_s`` (then 429, audited as
denied), and each grant's audit entry says how many that physician had in the window.
"""

from __future__ import annotations

import uuid
from datetime import timedelta
from typing import Any

import httpx
import pytest
from sqlalchemy import select, update

from admin.config import AdminSettings
from shared.db import AuditEvent, BreakGlassGrant, utcnow
from shared.db.engine import make_engine, make_sessionmaker
from tests.admin.world import World, ok

GOOD = "patient collapsed, treating physician unreachable"
#: The defaults: three grants per physician an hour.
MAX_GRANTS, WINDOW_S = 3, 3600


async def _grant(
    client: httpx.AsyncClient, world: World, who: str, patient: str, reason: str
) -> Any:
    return await client.post(
        f"/patients/{world[patient]}/break-glass",
        headers=world.headers[who],
        json={"reason": reason},
    )


async def _db(settings: AdminSettings, statement: Any) -> list[Any]:
    engine = make_engine(settings.resolved_database_url)
    try:
        async with make_sessionmaker(engine)() as db:
            if statement.is_select:
                return list((await db.scalars(statement)).all())
            await db.execute(statement)
            await db.commit()
            return []
    finally:
        await engine.dispose()


@pytest.mark.parametrize(
    "reason",
    [
        "aaaaaaaaaa",
        "x" * 200,
        "help help help help",
        "emergency emergency",
        "1234567890 1234567890",
        "!!!!!!!!!!.........",
        "ab ba abab baba",
        "a b c d e f g h i j",
    ],
)
async def test_degenerate_reasons_are_refused(
    client: httpx.AsyncClient, world: World, reason: str
) -> None:
    r = await _grant(client, world, "doc2", "p1", reason)
    assert r.status_code == 422, r.text
    assert (
        await client.get(f"/patients/{world['p1']}", headers=world.headers["doc2"])
    ).status_code == 403


async def test_a_real_reason_is_accepted(client: httpx.AsyncClient, world: World) -> None:
    for reason in (GOOD, "cardiac arrest, ward 4"):
        await ok(await _grant(client, world, "doc2", "p1", reason), 201)


async def test_grants_are_rate_limited_per_physician_and_flagged(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    for patient in ("p1", "p3", "p1"):
        await ok(await _grant(client, world, "doc2", patient, GOOD), 201)
    refused = await _grant(client, world, "doc2", "p3", GOOD)
    assert refused.status_code == 429, refused.text
    assert 1 <= int(refused.headers["retry-after"]) <= WINDOW_S
    # No grant came of it.
    grants = await _db(
        settings, select(BreakGlassGrant).where(BreakGlassGrant.user_id == uuid.UUID(world["doc2"]))
    )
    assert len(grants) == 3
    # Another physician is not held by doc2's grants.
    await ok(await _grant(client, world, "doc3", "p1", GOOD), 201)

    entries = await _db(
        settings,
        select(AuditEvent)
        .where(
            AuditEvent.actor_id == uuid.UUID(world["doc2"]), AuditEvent.entity_type == "BreakGlass"
        )
        .order_by(AuditEvent.seq),
    )
    assert [e.outcome.value for e in entries] == ["success"] * 3 + ["denied"]
    assert [e.detail["grants_in_window"] for e in entries] == [1, 2, 3, 3]
    assert [e.detail["repeated"] for e in entries[:3]] == [False, True, True]
    assert entries[3].detail["rate_limited"] is True and entries[3].patient_id == uuid.UUID(
        world["p3"]
    )

    # Grants older than the window no longer count.
    await _db(
        settings,
        update(BreakGlassGrant).values(granted_at=utcnow() - timedelta(seconds=WINDOW_S + 1)),
    )
    await ok(await _grant(client, world, "doc2", "p3", GOOD), 201)
