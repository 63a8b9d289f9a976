"""Reading and attacking the stored audit trail from tests (direct database access)."""

from __future__ import annotations

import json
import os
from typing import Any

from sqlalchemy import text

from admin.config import AdminSettings
from shared.db.engine import make_engine
from tests.conftest import run_telemed


async def execute(url: str, *statements: str, bypass_triggers: bool = False) -> None:
    """Run SQL as the database owner; with ``bypass_triggers`` as an attacker who owns the
    tables would (PostgreSQL: replica role; SQLite: drop the append-only triggers)."""
    engine = make_engine(url)
    try:
        async with engine.begin() as conn:
            if bypass_triggers:
                if conn.dialect.name == "postgresql":
                    await conn.execute(text("SET LOCAL session_replication_role = replica"))
                else:
                    await conn.execute(text("DROP TRIGGER IF EXISTS audit_event_no_update"))
                    await conn.execute(text("DROP TRIGGER IF EXISTS audit_event_no_delete"))
            for sql in statements:
                await conn.execute(text(sql))
    finally:
        await engine.dispose()


async def rows(url: str, sql: str, **params: Any) -> list[dict[str, Any]]:
    engine = make_engine(url)
    try:
        async with engine.connect() as conn:
            result = await conn.execute(text(sql), params)
            return [dict(r._mapping) for r in result]
    finally:
        await engine.dispose()


async def head_seq(settings: AdminSettings) -> int:
    found = await rows(
        settings.resolved_database_url, "SELECT coalesce(max(seq), 0) AS s FROM audit_event"
    )
    return int(found[0]["s"])


async def entries_since(settings: AdminSettings, seq: int) -> list[dict[str, Any]]:
    """Entries after ``seq``, oldest first; ids as text, ``detail`` decoded."""
    found = await rows(
        settings.resolved_database_url,
        "SELECT * FROM audit_event WHERE seq > :s ORDER BY seq",
        s=seq,
    )
    out = []
    for r in found:
        for name in ("actor_id", "patient_id"):
            r[name] = None if r[name] is None else _uuid_text(r[name])
        if isinstance(r["detail"], str):
            r["detail"] = json.loads(r["detail"])
        out.append(r)
    return out


def _uuid_text(value: Any) -> str:
    s = str(value).replace("-", "")
    return f"{s[:8]}-{s[8:12]}-{s[12:16]}-{s[16:20]}-{s[20:]}"


def verify(
    settings: AdminSettings, *args: str, env: dict[str, str] | None = None
) -> tuple[int, dict[str, Any], str]:
    """``telemed admin audit verify`` on the test's workdir and database (a child process)."""
    full_env = {
        **os.environ,
        "TELEMED_DATABASE_URL": settings.resolved_database_url,
        **(env or {}),
    }
    proc = run_telemed(
        "admin", "audit", "verify", "--workdir", str(settings.workdir), *args, env=full_env
    )
    try:
        report = json.loads(proc.stdout) if proc.stdout.strip() else {}
    except json.JSONDecodeError:
        report = {"stdout": proc.stdout}
    return proc.returncode, report, proc.stderr
