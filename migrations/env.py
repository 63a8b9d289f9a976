"""Alembic environment (async template).

Run from code (:mod:`shared.db.migrate`) a connection arrives in ``config.attributes``; run as
``alembic upgrade head`` the URL comes from ``TELEMED_DATABASE_URL`` (or ``sqlalchemy.url``).
"""

from __future__ import annotations

import asyncio
import os
from typing import Any

from alembic import context

import shared.db  # noqa: F401  (registers every table)
from shared.db.base import Base
from shared.db.engine import make_engine

config = context.config
target_metadata = Base.metadata


def _configure(connection: Any) -> None:
    context.configure(
        connection=connection,
        target_metadata=target_metadata,
        render_as_batch=connection.dialect.name == "sqlite",
        compare_type=True,
    )
    with context.begin_transaction():
        context.run_migrations()


async def _online_async(url: str) -> None:
    engine = make_engine(url)
    try:
        async with engine.begin() as conn:
            await conn.run_sync(_configure)
    finally:
        await engine.dispose()


def main() -> None:
    connection = config.attributes.get("connection")
    if connection is not None:
        _configure(connection)
        return
    url = os.environ.get("TELEMED_DATABASE_URL") or config.get_main_option("sqlalchemy.url")
    if not url:
        raise SystemExit("set TELEMED_DATABASE_URL to the database to migrate")
    asyncio.run(_online_async(url))


if context.is_offline_mode():
    raise SystemExit("offline (SQL script) mode is not supported; run against a database")
main()
