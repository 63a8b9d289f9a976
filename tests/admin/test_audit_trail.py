"""The stored audit trail: append-only, and checked by ``telemed admin audit verify``."""

from __future__ import annotations

import json
import os

import httpx
import pytest
from sqlalchemy import text
from sqlalchemy.exc import DBAPIError

from admin.config import AdminSettings
from shared.db.engine import make_engine
from tests.admin.world import World
from tests.conftest import run_telemed


async def _execute(url: str, *statements: str, bypass_triggers: bool = False) -> None:
    engine = make_engine(url)
    try:
        async with engine.begin() as conn:
            if bypass_triggers:  # what an attacker with full database access could do
                if conn.dialect.name == "postgresql":
                    await conn.execute(text("SET LOCAL session_replication_role = replica"))
                else:
                    await conn.execute(text("DROP TRIGGER IF EXISTS audit_event_no_update"))
                    await conn.execute(text("DROP TRIGGER IF EXISTS audit_event_no_delete"))
            for sql in statements:
                await conn.execute(text(sql))
    finally:
        await engine.dispose()


def _verify(settings: AdminSettings) -> tuple[int, dict[str, object], str]:
    env = {**os.environ, "TELEMED_DATABASE_URL": settings.resolved_database_url}
    proc = run_telemed("admin", "audit", "verify", "--workdir", str(settings.workdir), env=env)
    return proc.returncode, json.loads(proc.stdout), proc.stderr


@pytest.mark.parametrize(
    "sql",
    [
        "UPDATE audit_event SET entity_id = 'x' WHERE seq = 1",
        "DELETE FROM audit_event WHERE seq = 1",
    ],
)
async def test_database_refuses_update_and_delete(
    world: World, settings: AdminSettings, sql: str
) -> None:
    with pytest.raises(DBAPIError, match="append-only"):
        await _execute(settings.resolved_database_url, sql)


async def test_verify_passes_on_an_intact_trail(world: World, settings: AdminSettings) -> None:
    rc, report, _ = _verify(settings)
    assert rc == 0 and report["ok"] is True and report["entries"] > 20


@pytest.mark.parametrize("tamper", ["modify", "delete", "insert"])
async def test_verify_detects_tampering(
    world: World, settings: AdminSettings, tamper: str, client: httpx.AsyncClient
) -> None:
    url = settings.resolved_database_url
    if tamper == "modify":
        sql = ["UPDATE audit_event SET outcome = 'denied' WHERE seq = 5"]
    elif tamper == "delete":
        sql = ["DELETE FROM audit_event WHERE seq = 7"]
    else:  # copy row 3 in as a new last row with a plausible seq and link
        sql = [
            "INSERT INTO audit_event SELECT seq + 1000, recorded_at, actor_kind, actor_id, "
            "actor_role, action, entity_type, entity_id, patient_id, outcome, break_glass, "
            "reason, request_id, source_ip, detail, prev_mac, mac FROM audit_event "
            "WHERE seq = 3"
        ]
    await _execute(url, *sql, bypass_triggers=True)
    rc, report, stderr = _verify(settings)
    assert rc == 3, stderr
    assert report["ok"] is False and report["problems"]
    assert stderr.strip().startswith("telemed: error: audit trail broken")
    assert len(stderr.strip().splitlines()) == 1
