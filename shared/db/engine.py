"""The async engine and session factory, with the per-backend rules the records rely on.

SQLite (embedded default): the database file created 0600 (SQLite gives its ``-wal`` and
``-shm`` the same mode), foreign keys on, WAL journal with ``synchronous = FULL`` (a commit,
and so every audit entry, survives a power loss), a busy timeout, every transaction
opened with ``BEGIN IMMEDIATE`` (writers are serialised before they read), and one
connection per process, so a service's concurrent requests queue in the event loop rather
than in SQLite's sleeping busy handler (other processes, e.g. the CLI, still use the latter). That
makes the booking overlap check and the audit chain append race-free. PostgreSQL: the
exclusion constraint and an advisory lock do the same (see :mod:`shared.db.scheduling` and
:mod:`shared.db.audit`).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from sqlalchemy import event
from sqlalchemy.engine import make_url
from sqlalchemy.ext.asyncio import (
    AsyncEngine,
    AsyncSession,
    async_sessionmaker,
    create_async_engine,
)

from shared.errors import ConfigurationError

SQLITE_BUSY_TIMEOUT_MS = 30_000
SUPPORTED_DRIVERS = ("sqlite+aiosqlite", "postgresql+asyncpg")


def make_engine(url: str, **kwargs: Any) -> AsyncEngine:
    """Create the async engine for ``url`` (``sqlite+aiosqlite`` or ``postgresql+asyncpg``).

    SQL parameters are always hidden (``hide_parameters``): they hold names, MRNs and
    clinical values, and would otherwise appear in every database error's message (and so
    in the services' logs) and in echoed statements.
    """
    kwargs["hide_parameters"] = True
    try:
        parsed = make_url(url)
    except Exception as exc:  # sqlalchemy.exc.ArgumentError
        raise ConfigurationError(f"database URL is not valid: {exc}") from exc
    if parsed.drivername not in SUPPORTED_DRIVERS:
        raise ConfigurationError(
            f"database driver {parsed.drivername!r} is not supported; "
            f"use one of {', '.join(SUPPORTED_DRIVERS)}"
        )
    if parsed.drivername.startswith("sqlite"):
        path = sqlite_file(url)
        if path is not None:
            _create_private(path)
        # One connection per process: concurrent requests queue for it in the event loop
        # (cheap) instead of in SQLite's busy handler, which sleeps up to 100 ms a retry.
        kwargs.setdefault("pool_size", 1)
        kwargs.setdefault("max_overflow", 0)
        kwargs.setdefault("pool_timeout", 60)
        engine = create_async_engine(
            parsed, connect_args={"timeout": SQLITE_BUSY_TIMEOUT_MS / 1000}, **kwargs
        )
        _configure_sqlite(engine)
        return engine
    kwargs.setdefault("pool_size", 20)
    kwargs.setdefault("max_overflow", 20)
    kwargs.setdefault("pool_recycle", 1800)  # seconds; no pre-ping round trip per request
    return create_async_engine(parsed, **kwargs)


def _configure_sqlite(engine: AsyncEngine) -> None:
    @event.listens_for(engine.sync_engine, "connect")
    def _on_connect(dbapi_connection: Any, _record: Any) -> None:
        # Take transaction control from the driver so that BEGIN IMMEDIATE below is ours.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute("PRAGMA foreign_keys = ON")
        cursor.execute("PRAGMA journal_mode = WAL")
        cursor.execute("PRAGMA synchronous = FULL")
        cursor.execute(f"PRAGMA busy_timeout = {SQLITE_BUSY_TIMEOUT_MS}")
        cursor.close()

    @event.listens_for(engine.sync_engine, "begin")
    def _on_begin(conn: Any) -> None:
        conn.exec_driver_sql("BEGIN IMMEDIATE")


def sqlite_file(url: str) -> Path | None:
    """The database file of a SQLite ``url``; ``None`` for another database, in memory, or
    a URL that is not valid (:func:`make_engine` says why)."""
    try:
        parsed = make_url(url)
    except Exception:  # sqlalchemy.exc.ArgumentError
        return None
    if not parsed.drivername.startswith("sqlite") or parsed.database in (None, "", ":memory:"):
        return None
    return Path(parsed.database)


def database_files(url: str) -> list[Path]:
    """The files a SQLite ``url``'s data lives in (the database, its ``-wal`` and ``-shm``);
    none for PostgreSQL."""
    path = sqlite_file(url)
    if path is None:
        return []
    return [path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")]


def _create_private(path: Path) -> None:
    """Create a missing database file with mode 0600, whatever the umask (an empty file is
    an empty SQLite database); SQLite reports a missing folder itself, on connecting."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError:
        return
    os.close(fd)


def make_sessionmaker(engine: AsyncEngine) -> async_sessionmaker[AsyncSession]:
    """Sessions that keep loaded attributes after commit (safe to serialise responses)."""
    return async_sessionmaker(engine, expire_on_commit=False)
