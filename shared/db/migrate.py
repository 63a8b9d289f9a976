"""Run the Alembic migrations in ``migrations/`` from code (``telemed admin init``, tests).

The same history serves the ``alembic`` command through ``alembic.ini`` at the repo root.
"""

from __future__ import annotations

from importlib.resources import files
from typing import Any

from alembic import command
from alembic.config import Config
from sqlalchemy.ext.asyncio import AsyncConnection

from shared.db.engine import make_engine


def alembic_config(url: str) -> Config:
    """An Alembic config pointing at the packaged ``migrations`` folder and ``url``."""
    cfg = Config()
    cfg.set_main_option("script_location", str(files("migrations")))
    cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


async def _run(url: str, fn: Any, revision: str) -> None:
    engine = make_engine(url)
    try:
        async with engine.begin() as conn:
            await conn.run_sync(_with_connection, url, fn, revision)
    finally:
        await engine.dispose()


def _with_connection(sync_conn: Any, url: str, fn: Any, revision: str) -> None:
    cfg = alembic_config(url)
    cfg.attributes["connection"] = sync_conn
    fn(cfg, revision)


async def upgrade(url: str, revision: str = "head") -> None:
    """Upgrade the database at ``url`` to ``revision``."""
    await _run(url, command.upgrade, revision)


async def downgrade(url: str, revision: str = "base") -> None:
    """Downgrade the database at ``url`` to ``revision``."""
    await _run(url, command.downgrade, revision)


async def current_revision(conn: AsyncConnection) -> str | None:
    """The revision the database is at, or ``None`` before the first migration."""
    from alembic.runtime.migration import MigrationContext

    def _get(sync_conn: Any) -> str | None:
        return MigrationContext.configure(sync_conn).get_current_revision()

    return await conn.run_sync(_get)
