"""Initialising a service's working directory and database; verifying the audit trail."""

from __future__ import annotations

import uuid

from sqlalchemy import select

from admin.config import AdminSettings
from shared.db import Role, User
from shared.db.audit import AuditAction, append_audit, verify_audit
from shared.db.engine import make_engine, make_sessionmaker
from shared.db.migrate import upgrade
from shared.errors import ConfigurationError
from shared.security import atrest
from shared.security.auditchain import ChainReport
from shared.security.keys import Keyring
from shared.security.passwords import MIN_PASSWORD_LENGTH, Passwords
from shared.security.tls import ensure_local_tls


def prepare_workdir(settings: AdminSettings) -> list[str]:
    """At ``admin init`` and ``admin serve``: the process's files private (umask 0o077), the
    workdir created 0700, and a loud warning (log and stderr) about a workdir or database
    file other users can access (:func:`shared.security.atrest.prepare_workdir`).

    Returns the warnings.
    """
    return atrest.prepare_workdir(settings.workdir, settings.resolved_database_url)


async def initialise(settings: AdminSettings, username: str, password: str) -> bool:
    """Create workdir, keys, TLS files and schema; create the first admin if none exists.

    Returns whether an admin account was created. Safe to run again.
    """
    if len(password) < MIN_PASSWORD_LENGTH:
        raise ConfigurationError(
            f"TELEMED_ADMIN_PASSWORD must have at least {MIN_PASSWORD_LENGTH} characters"
        )
    settings.workdir.mkdir(mode=atrest.PRIVATE_DIR, parents=True, exist_ok=True)
    keys = Keyring.load(settings.keys_dir, create=True)
    ensure_local_tls(settings.tls_dir, (settings.host,))
    url = settings.resolved_database_url
    await upgrade(url)
    engine = make_engine(url)
    try:
        async with make_sessionmaker(engine)() as db:
            if await db.scalar(select(User.id).where(User.role == Role.admin).limit(1)):
                return False
            user = User(
                id=uuid.uuid4(),
                username=username,
                display_name="Administrator",
                role=Role.admin,
                password_hash=Passwords(settings.password_policy).hash(password),
            )
            db.add(user)
            await db.flush()
            await append_audit(
                db,
                keys.audit_key,
                actor_kind="system",
                action=AuditAction.create,
                entity_type="User",
                entity_id=str(user.id),
                outcome="success",
            )
            await db.commit()
            return True
    finally:
        await engine.dispose()


async def verify_audit_trail(settings: AdminSettings) -> ChainReport:
    keys = Keyring.load(settings.keys_dir)
    engine = make_engine(settings.resolved_database_url)
    try:
        async with make_sessionmaker(engine)() as db:
            return await verify_audit(db, keys.audit_key)
    finally:
        await engine.dispose()
