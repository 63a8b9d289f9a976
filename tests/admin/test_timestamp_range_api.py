"""An out-of-range date-time in a query or a body is a 422 naming the field, never a 500
(issue 13: ``0001-01-01T00:30:00+01:00`` overflowed in the database layer, a 500 whose log
held the statement), on both databases."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from typing import Any

import httpx
import pytest
from fastapi import FastAPI

from tests.admin.world import World, booking

YEAR_0 = "0001-01-01T00:30:00+01:00"  # year 0 once in UTC
YEAR_10000 = "9999-12-31T23:30:00-01:00"
LATE = "2201-01-01T09:00:00Z"
EARLY = "1899-12-31T12:00:00Z"


@pytest.fixture
async def api(app: FastAPI) -> AsyncIterator[httpx.AsyncClient]:
    """A client that sees a 500 as the status it is (the shared one raises the error)."""
    transport = httpx.ASGITransport(app=app, raise_app_exceptions=False)
    async with httpx.AsyncClient(transport=transport, base_url="http://admin.test") as c:
        yield c


def _refused(resp: httpx.Response, field: str) -> None:
    assert resp.status_code == 422, f"{resp.request.method} {resp.request.url}: {resp.text}"
    errors: list[dict[str, Any]] = resp.json()["errors"]
    assert [e["field"] for e in errors] == [field], errors
    assert "outside the supported range" in errors[0]["message"]


async def test_out_of_range_instants_are_422(
    api: httpx.AsyncClient, world: World, caplog: pytest.LogCaptureFixture
) -> None:
    h = world.headers["admin"]
    with caplog.at_level(logging.INFO):
        _refused(await api.get("/appointments", headers=h, params={"from": YEAR_0}), "query.from")
        _refused(await api.get("/visits", headers=h, params={"to": YEAR_10000}), "query.to")
        robot = world["robot1"]
        agenda = await api.get(f"/robots/{robot}/agenda", headers=h, params={"from": EARLY})
        _refused(agenda, "query.from")
        body = booking(world)
        body["starts_at"] = YEAR_0
        _refused(await api.post("/appointments", headers=h, json=body), "body.starts_at")
        body = booking(world)
        body["ends_at"] = LATE
        _refused(await api.post("/appointments", headers=h, json=body), "body.ends_at")
        visit = world["v1"]
        change = {"period_start": EARLY}
        _refused(await api.patch(f"/visits/{visit}", headers=h, json=change), "body.period_start")
    assert not [r for r in caplog.records if r.levelno >= logging.ERROR]
