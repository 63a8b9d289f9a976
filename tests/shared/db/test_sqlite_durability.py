"""SQLite commits are durable against power loss: ``synchronous = FULL`` on every connection
(issue 13: NORMAL could lose the last audited transactions in WAL mode)."""

from __future__ import annotations

from pathlib import Path

from sqlalchemy import text

from shared.db.engine import make_engine

FULL = 2


async def test_every_sqlite_connection_syncs_fully(tmp_path: Path) -> None:
    engine = make_engine(f"sqlite+aiosqlite:///{tmp_path / 'telemed.db'}")
    try:
        async with engine.connect() as conn:
            assert (await conn.execute(text("PRAGMA synchronous"))).scalar_one() == FULL
            assert (await conn.execute(text("PRAGMA journal_mode"))).scalar_one() == "wal"
    finally:
        await engine.dispose()
