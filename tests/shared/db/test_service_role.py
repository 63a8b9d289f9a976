"""The services' database role in production (PostgreSQL): no DDL, no way around the
append-only triggers, while the services work as usual.

Issue 13: the application's role owned the tables, so it could disable the triggers (or
``SET session_replication_role = replica``) and delete entries. Migrations run as the owner;
the services connect as a role given :func:`shared.db.audit.service_role_grants`.
"""

from __future__ import annotations

import os
import uuid
from collections.abc import AsyncIterator
from pathlib import Path

import asyncpg
import httpx
import pytest

from admin.app import create_app
from admin.config import AdminSettings
from shared.security.keys import Keyring
from tests.admin.world import build_world, ok
from tests.conftest import _dsn, run_telemed


def _as_role(url: str, role: str, password: str) -> str:
    scheme, rest = url.split("://", 1)
    host = rest.split("@", 1)[-1]
    return f"{scheme}://{role}:{password}@{host}"


#: Database roles are PostgreSQL's (SQLite has one file and its triggers).
pytestmark = pytest.mark.parametrize("backend", ["postgresql"])


@pytest.fixture
async def service_url(backend: str, db_url: str) -> AsyncIterator[str]:
    """A login role with the services' grants on the test database (tables owned by the
    migrating role); dropped afterwards."""
    from shared.db.audit import service_role_grants

    role = f"telemed_svc_{uuid.uuid4().hex[:8]}"
    password = uuid.uuid4().hex
    owner = await asyncpg.connect(_dsn(db_url))
    try:
        try:
            await owner.execute(f"CREATE ROLE \"{role}\" LOGIN PASSWORD '{password}'")
        except asyncpg.InsufficientPrivilegeError:
            pytest.skip("the test database user may not create roles")
        for statement in service_role_grants(role):
            await owner.execute(statement)
        yield _as_role(db_url, role, password)
    finally:
        await owner.execute(f'DROP OWNED BY "{role}"')
        await owner.close()
        postgres = await asyncpg.connect(_dsn(db_url).rsplit("/", 1)[0] + "/postgres")
        try:
            await postgres.execute(f'DROP ROLE IF EXISTS "{role}"')
        finally:
            await postgres.close()


REFUSED = [
    ("ALTER TABLE audit_event DISABLE TRIGGER ALL", "must be owner"),
    ("ALTER TABLE audit_event DISABLE TRIGGER audit_event_no_change", "must be owner"),
    ("DROP TRIGGER audit_event_no_change ON audit_event", "must be owner"),
    ("SET session_replication_role = replica", "permission denied to set parameter"),
    ("DELETE FROM audit_event", "permission denied for table audit_event"),
    ("UPDATE audit_event SET reason = 'x'", "permission denied for table audit_event"),
    ("TRUNCATE audit_event", "permission denied for table audit_event"),
    ("DROP TABLE audit_event", "must be owner"),
    ("UPDATE encounter_comment SET body = 'x'", "permission denied for table encounter_comment"),
    ("DELETE FROM encounter_comment", "permission denied for table encounter_comment"),
    ("ALTER TABLE patient ADD COLUMN x int", "must be owner"),
    ("CREATE TABLE scratch (x int)", "permission denied for schema public"),
    (
        "CREATE OR REPLACE FUNCTION audit_event_append_only() RETURNS trigger "
        "LANGUAGE plpgsql AS $$ BEGIN RETURN NULL; END $$",
        "permission denied for schema public|must be owner",
    ),
    ("UPDATE alembic_version SET version_num = '0001'", "permission denied"),
]


async def test_service_role_cannot_disable_triggers_or_delete_entries(service_url: str) -> None:
    conn = await asyncpg.connect(_dsn(service_url))
    try:
        assert await conn.fetchval("SELECT count(*) FROM audit_event") >= 0  # may read
        for sql, message in REFUSED:
            with pytest.raises(asyncpg.PostgresError, match=message):
                await conn.execute(sql)
        flags = await conn.fetchrow(
            "SELECT rolsuper, rolcreaterole, rolcreatedb, rolbypassrls, rolreplication "
            "FROM pg_roles WHERE rolname = current_user"
        )
        assert not any(flags.values())
        owner = await conn.fetchval(
            "SELECT tableowner FROM pg_tables WHERE tablename = 'audit_event'"
        )
        assert owner != await conn.fetchval("SELECT current_user")
    finally:
        await conn.close()


async def test_services_work_as_the_service_role(service_url: str, tmp_path: Path) -> None:
    settings = AdminSettings(
        workdir=tmp_path / "svc",
        database_url=service_url,
        tls=False,
        argon2_time_cost=1,
        argon2_memory_kib=64,
        argon2_parallelism=1,
    )
    keys = Keyring.load(settings.keys_dir, create=True)
    app = create_app(settings, keys)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app, client=("127.0.0.1", 50000))
        async with httpx.AsyncClient(transport=transport, base_url="http://admin.test") as client:
            world = await build_world(client, settings)
            h = world.headers["admin"]
            await ok(await client.get("/visits", headers=world.headers["doc1"]))
            await ok(
                await client.patch(
                    f"/visits/{world['v1']}", headers=h, json={"status": "cancelled"}
                )
            )
            r = await client.delete(f"/patients/{world['p1']}/care-team/{world['doc1']}", headers=h)
            assert r.status_code == 204
    env = {**os.environ, "TELEMED_DATABASE_URL": service_url}
    proc = run_telemed("admin", "audit", "verify", "--workdir", str(settings.workdir), env=env)
    assert proc.returncode == 0, proc.stderr
