"""A visit's comments are append-only: every version kept with its author and time.

Issue 13: under break-glass another physician overwrote (or could null) the visit's
comments, and nothing kept what had been there or who changed it.
"""

from __future__ import annotations

from datetime import datetime

import httpx
import pytest
from sqlalchemy.exc import DBAPIError

from admin.config import AdminSettings
from tests.admin.audit_helpers import entries_since, execute, head_seq
from tests.admin.world import World, ok

REASON = "patient collapsed, treating physician unreachable"


async def test_comments_keep_every_version_with_author_and_time(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    v1 = f"/visits/{world['v1']}"
    doc1, doc2 = world.headers["doc1"], world.headers["doc2"]
    first = await ok(await client.patch(v1, headers=doc1, json={"comments": "edges closing"}))
    assert first["comments"] == "edges closing"
    await ok(
        await client.post(
            f"/patients/{world['p1']}/break-glass", headers=doc2, json={"reason": REASON}
        ),
        201,
    )
    second = await ok(await client.patch(v1, headers=doc2, json={"comments": "overwritten"}))
    assert second["comments"] == "overwritten"  # the visit shows the newest version
    r = await client.patch(v1, headers=doc2, json={"comments": None})
    assert r.status_code == 422  # comments are never nulled
    assert (await ok(await client.get(v1, headers=doc1)))["comments"] == "overwritten"

    history = await ok(await client.get(f"{v1}/comments", headers=doc1))
    assert [c["version"] for c in history] == [1, 2]
    assert [c["body"] for c in history] == ["edges closing", "overwritten"]
    assert [c["author_id"] for c in history] == [world["doc1"], world["doc2"]]
    assert [c["break_glass"] for c in history] == [False, True]
    times = [datetime.fromisoformat(c["written_at"]) for c in history]
    assert times == sorted(times) and all(t.utcoffset() is not None for t in times)

    third = await ok(await client.post(f"{v1}/comments", headers=doc1, json={"body": "3rd"}), 201)
    assert third["version"] == 3 and third["author_id"] == world["doc1"]
    listing = await ok(await client.get("/visits", headers=doc1))
    assert {v["id"]: v["comments"] for v in listing["items"]}[world["v1"]] == "3rd"
    for who in ("admin", "nurse1", "doc3"):  # the notes are for physicians who may see it
        r = await client.get(f"{v1}/comments", headers=world.headers[who])
        assert r.status_code in (403, 404), who


async def test_reading_the_history_is_audited(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    v1 = f"/visits/{world['v1']}"
    await ok(await client.patch(v1, headers=world.headers["doc1"], json={"comments": "a"}))
    mark = await head_seq(settings)
    await ok(await client.get(f"{v1}/comments", headers=world.headers["doc1"]))
    new = await entries_since(settings, mark)
    assert len(new) == 1 and new[0]["action"] == "R" and new[0]["patient_id"] == world["p1"]


@pytest.mark.parametrize(
    "sql",
    [
        "UPDATE encounter_comment SET body = 'rewritten'",
        "DELETE FROM encounter_comment",
    ],
)
async def test_the_database_refuses_to_change_the_history(
    client: httpx.AsyncClient, world: World, settings: AdminSettings, sql: str
) -> None:
    v1 = f"/visits/{world['v1']}"
    await ok(await client.patch(v1, headers=world.headers["doc1"], json={"comments": "kept"}))
    with pytest.raises(DBAPIError, match="append-only"):
        await execute(settings.resolved_database_url, sql)
