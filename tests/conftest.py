"""Fixtures shared by the whole suite: databases on both backends, the admin app, clients.

PostgreSQL: the server named by ``TELEMED_TEST_POSTGRES_URL`` (default: the local one on
127.0.0.1:5432). Each test gets a fresh database cloned from a migrated template. Where no
server answers, the PostgreSQL cases are skipped with one loud line, unless
``TELEMED_REQUIRE_POSTGRES=1`` (set by ``.ci/run``), which turns that into a failure.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import subprocess
import sys
import uuid
from collections.abc import AsyncIterator, Iterator
from pathlib import Path
from typing import Any

import asyncpg
import httpx
import pytest
from fastapi import FastAPI
from hypothesis import settings as hypothesis_settings

from admin.app import create_app
from admin.config import AdminSettings
from shared.db.migrate import upgrade
from shared.security.keys import Keyring

PG_URL = os.environ.get(
    "TELEMED_TEST_POSTGRES_URL", "postgresql+asyncpg://postgres@127.0.0.1:5432/postgres"
)
REQUIRE_PG = os.environ.get("TELEMED_REQUIRE_POSTGRES") == "1"
# Property tests run the same examples on every run (Hypothesis' "ci" profile: derandomised,
# no example database, no too-slow health check on a loaded machine), so a test fails for a
# change, never by chance. HYPOTHESIS_PROFILE=default explores new examples (a fuzzing run).
hypothesis_settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
BACKENDS = ("sqlite", "postgresql")
TEST_PASSWORD = "correct-horse-battery-staple"


def _dsn(url: str) -> str:
    return url.replace("postgresql+asyncpg://", "postgresql://")


def _with_db(url: str, name: str) -> str:
    base, _, _ = url.rpartition("/")
    return f"{base}/{name}"


async def _pg_exec(sql: str, attempts: int = 3) -> None:
    """Run one statement on the server's maintenance database.

    A connection that does not come up within 20 s is tried again (``attempts`` in all): on a
    loaded CI machine a connect once took over 5 s and failed a test's teardown. Errors the
    server returns are not retried.
    """
    for attempt in range(1, attempts + 1):
        try:
            conn = await asyncpg.connect(_dsn(PG_URL), timeout=20)
        except (TimeoutError, OSError):
            if attempt == attempts:
                raise
            await asyncio.sleep(1.0)
            continue
        try:
            await conn.execute(sql)
        finally:
            await conn.close()
        return


@pytest.fixture(scope="session")
def pg_template() -> Iterator[str | None]:
    """A migrated template database on the PostgreSQL server, or None without a server."""
    try:
        asyncio.run(_pg_exec("SELECT 1", attempts=1))
    except (OSError, asyncpg.PostgresError, TimeoutError) as exc:
        message = f"PostgreSQL at {PG_URL} does not answer ({exc}): PostgreSQL tests SKIPPED"
        print(f"\n{'!' * 20} {message} {'!' * 20}", file=sys.stderr)
        if REQUIRE_PG:
            pytest.fail(f"TELEMED_REQUIRE_POSTGRES=1 but {message}")
        yield None
        return
    name = f"telemed_tmpl_{uuid.uuid4().hex[:8]}"
    asyncio.run(_pg_exec(f'CREATE DATABASE "{name}"'))
    try:
        asyncio.run(upgrade(_with_db(PG_URL, name)))
        yield name
    finally:
        asyncio.run(_pg_exec(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))


@pytest.fixture(scope="session")
def sqlite_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("tmpl") / "template.db"
    asyncio.run(upgrade(f"sqlite+aiosqlite:///{path}"))
    return path


@pytest.fixture(params=BACKENDS)
def backend(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def db_url(
    backend: str, tmp_path: Path, sqlite_template: Path, pg_template: str | None
) -> Iterator[str]:
    """A fresh, migrated database of ``backend`` for one test."""
    if backend == "sqlite":
        path = tmp_path / "telemed.db"
        shutil.copyfile(sqlite_template, path)
        yield f"sqlite+aiosqlite:///{path}"
        return
    if pg_template is None:
        pytest.skip("PostgreSQL server not available (see the loud line above)")
    name = f"telemed_test_{uuid.uuid4().hex[:10]}"
    asyncio.run(_pg_exec(f'CREATE DATABASE "{name}" TEMPLATE "{pg_template}"'))
    try:
        yield _with_db(PG_URL, name)
    finally:
        asyncio.run(_pg_exec(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))


@pytest.fixture
def settings(tmp_path: Path, db_url: str) -> AdminSettings:
    """Admin settings on a temp workdir; argon2 made cheap so the suite stays quick."""
    return AdminSettings(
        workdir=tmp_path / "work",
        database_url=db_url,
        tls=False,
        argon2_time_cost=1,
        argon2_memory_kib=64,
        argon2_parallelism=1,
    )


@pytest.fixture
def keys(settings: AdminSettings) -> Keyring:
    return Keyring.load(settings.keys_dir, create=True)


@pytest.fixture
async def app(settings: AdminSettings, keys: Keyring) -> AsyncIterator[FastAPI]:
    application = create_app(settings, keys)
    async with application.router.lifespan_context(application):
        yield application


@pytest.fixture
async def client(app: FastAPI) -> AsyncIterator[httpx.AsyncClient]:
    transport = httpx.ASGITransport(app=app, client=("127.0.0.1", 50000))
    async with httpx.AsyncClient(transport=transport, base_url="http://admin.test") as c:
        yield c


def bearer(token: str) -> dict[str, str]:
    return {"Authorization": f"Bearer {token}"}


async def login(client: httpx.AsyncClient, username: str, password: str = TEST_PASSWORD) -> Any:
    resp = await client.post(
        "/auth/token", data={"grant_type": "password", "username": username, "password": password}
    )
    assert resp.status_code == 200, resp.text
    return resp.json()


def run_telemed(
    *args: str, env: dict[str, str] | None = None, timeout: float = 120
) -> subprocess.CompletedProcess[str]:
    """Run the real ``telemed`` command line in a child process (as users and scripts do)."""
    return subprocess.run(  # noqa: S603
        [sys.executable, "-m", "shared.cli_entry", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
        env=env,
    )


# --- pytest-xdist: `./dev test` runs the suite on two workers ----------------------------

SERVICES_GROUP = "services"


def _partition_port_search() -> None:
    """Each worker picks its free ports from its own slice of the search range.

    A port pick is released before the service it is for binds it (``free_udp_ports``,
    ``free_port``), and the file server binds its media ports only when a stream opens; in
    that window the other worker's tests could find the same ports free and take them (seen:
    a visit's server refused a stream, ``busy: the server's media port for this stream is
    taken``, when an in-process test on the other worker held it).
    """
    from admin import launcher
    from shared.net import udp

    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    count = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
    if not worker.startswith("gw") or count < 2:
        return
    k = int(worker[2:])
    for module in (udp, launcher):
        low, high = module._SEARCH
        step = (high - low) // count // 2 * 2  # slices start on even ports (RTP)
        module._SEARCH = (low + k * step, low + (k + 1) * step)


_partition_port_search()


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Work units for ``--dist loadgroup``: one test module each (its module fixtures built
    once), except that the end-to-end and browser tests (a whole hospital of processes
    each, using every core) form one unit, run one at a time on one worker while the other
    workers take the in-process tests."""
    for item in items:
        e2e = item.nodeid.startswith("tests/e2e/") or item.get_closest_marker("browser")
        group = SERVICES_GROUP if e2e else item.nodeid.partition("::")[0]
        item.add_marker(pytest.mark.xdist_group(group))
