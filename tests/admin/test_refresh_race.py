"""Refresh rotation is atomic: of parallel refreshes of one token only one wins (issue 13).

The losers are treated as reuse of a rotated token: the whole sign-in ends, the winner's new
refresh token included (RFC 6819 5.2.2.3), on SQLite and on PostgreSQL alike.
"""

from __future__ import annotations

import asyncio

import httpx

from tests.admin.world import World
from tests.conftest import login

PARALLEL = 8


async def test_parallel_refreshes_of_one_token_only_one_wins(
    client: httpx.AsyncClient, world: World
) -> None:
    tokens = await login(client, "nurse1")
    answers = await asyncio.gather(
        *(
            client.post("/auth/refresh", json={"refresh_token": tokens["refresh_token"]})
            for _ in range(PARALLEL)
        )
    )
    statuses = sorted(r.status_code for r in answers)
    assert statuses == [200] + [400] * (PARALLEL - 1), [r.text for r in answers]
    losers = [r for r in answers if r.status_code == 400]
    assert all(r.json()["error"] == "invalid_grant" for r in losers)
    assert all("already used" in r.json()["detail"] for r in losers)
    # Reuse ends the sign-in: the winner's new refresh token is revoked too.
    (winner,) = [r.json() for r in answers if r.status_code == 200]
    again = await client.post("/auth/refresh", json={"refresh_token": winner["refresh_token"]})
    assert again.status_code == 400
