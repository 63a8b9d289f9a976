"""Initialising a service's working directory and database; verifying the audit trail
against the heads kept outside the database, and signing checkpoints of it."""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

from sqlalchemy import select

from admin.config import AdminSettings
from shared.db import Role, User
from shared.db.audit import AuditAction, append_audit, verify_audit
from shared.db.engine import make_engine, make_sessionmaker
from shared.db.migrate import upgrade
from shared.errors import ConfigurationError
from shared.security import atrest
from shared.security.auditchain import Anchor, ChainReport
from shared.security.checkpoint import (
    AnchorConfig,
    HeadLogReport,
    anchor_config,
    append_record,
    generate_checkpoint_key,
    load_private_key,
    load_public_key,
    read_head_log,
    sign_checkpoint,
)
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
    anchors = anchor_config(url, settings.workdir)
    if anchors.checkpoint_key is not None and not anchors.checkpoint_key.exists():
        generate_checkpoint_key(anchors.checkpoint_key)  # apart from audit.key: move it away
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


@dataclass(frozen=True)
class AuditVerification:
    """The chain's report (anchors' problems included) and what the anchors were.

    Attributes
    ----------
    report : ChainReport
        The chain checked against every head kept outside the database.
    anchors : dict
        For the JSON output: the head log, its entries, checkpoints (and how many verify),
        the newest checkpoint, the expected head, warnings.
    """

    report: ChainReport
    anchors: dict[str, Any]

    @property
    def ok(self) -> bool:
        return self.report.ok


async def _verify(
    settings: AdminSettings,
    config: AnchorConfig,
    *,
    expect_head: Anchor | None = None,
    max_checkpoint_age_s: float | None = None,
    skip_unknown_keys: bool = False,
) -> AuditVerification:
    keys = Keyring.load(settings.keys_dir)
    public = load_public_key(config)
    log: HeadLogReport = read_head_log(config, public, skip_unknown_keys=skip_unknown_keys)
    anchors = list(log.anchors) + ([expect_head] if expect_head is not None else [])
    engine = make_engine(settings.resolved_database_url)  # after the log: no newer head
    try:
        async with make_sessionmaker(engine)() as db:
            report = await verify_audit(db, keys.audit_key, anchors)
    finally:
        await engine.dispose()
    problems = log.problems + report.problems
    newest = max(
        (at for anchor, at in log.verified_heads if anchor not in report.anchors_failed),
        default=None,
    )
    if max_checkpoint_age_s is not None:
        limit = datetime.now(UTC) - timedelta(seconds=max_checkpoint_age_s)
        if newest is None or newest < limit:
            seen = newest.isoformat() if newest else "none"
            problems.append(
                f"no verified checkpoint in the last {max_checkpoint_age_s:g} s (newest: {seen}): "
                "checkpoints deleted, or the checkpoint job is not running"
            )
    info = {
        "head_log": str(config.head_log) if config.head_log else None,
        "head_log_entries": log.entries,
        "checkpoints": log.checkpoints,
        "checkpoints_verified": log.checkpoints_verified,
        "checkpoint_problems": log.checkpoint_problems
        + sum(a.source.startswith("checkpoint") for a in report.anchors_failed),
        "newest_checkpoint": newest.isoformat() if newest else None,
        "checkpoint_public_key": str(config.public_key) if public is not None else None,
        "expected_head": f"{expect_head.seq}:{expect_head.mac}" if expect_head else None,
        "warnings": log.warnings,
    }
    return AuditVerification(
        ChainReport(
            entries=report.entries,
            head_seq=report.head_seq,
            head_mac=report.head_mac,
            problems=problems,
            anchors_checked=report.anchors_checked,
            anchors_failed=report.anchors_failed,
        ),
        info,
    )


async def verify_audit_trail(
    settings: AdminSettings,
    *,
    expect_head: Anchor | None = None,
    head_log: Path | None = None,
    public_key: Path | None = None,
    max_checkpoint_age_s: float | None = None,
) -> AuditVerification:
    """Check the whole chain, and against the head log, its signed checkpoints and an
    expected head (``telemed admin audit verify``).

    Parameters
    ----------
    settings : AdminSettings
        The workdir (``keys/audit.key``) and database.
    expect_head : Anchor, optional
        A head the operator kept (``--expect-head SEQ:MAC``).
    head_log, public_key : Path, optional
        Instead of ``TELEMED_AUDIT_HEAD_LOG`` / ``..._CHECKPOINT_PUBLIC_KEY`` and defaults.
    max_checkpoint_age_s : float, optional
        Require a verified checkpoint this recent.
    """
    config = anchor_config(
        settings.resolved_database_url, settings.workdir, head_log=head_log, public_key=public_key
    )
    return await _verify(
        settings, config, expect_head=expect_head, max_checkpoint_age_s=max_checkpoint_age_s
    )


async def make_checkpoint(
    settings: AdminSettings,
    *,
    checkpoint_key: Path | None = None,
    head_log: Path | None = None,
) -> tuple[AuditVerification, dict[str, Any] | None]:
    """Verify the chain, then sign its head into the head log (``telemed admin audit
    checkpoint``, from cron by the account that holds the checkpoint key).

    Returns the verification and the checkpoint written (``None``: the chain is broken,
    nothing signed). Checkpoints of other keys (a rotated one) are not held against it.

    Raises
    ------
    ConfigurationError
        No checkpoint key, or no head log to write to.
    """
    config = anchor_config(
        settings.resolved_database_url,
        settings.workdir,
        head_log=head_log,
        checkpoint_key=checkpoint_key,
    )
    if config.checkpoint_key is None or not config.checkpoint_key.exists():
        raise ConfigurationError(
            f"no checkpoint key at {config.checkpoint_key} (TELEMED_AUDIT_CHECKPOINT_KEY)"
        )
    log_path = config.head_log
    if log_path is None:
        raise ConfigurationError("no head log to write to (TELEMED_AUDIT_HEAD_LOG)")
    signer = load_private_key(config.checkpoint_key)
    config = AnchorConfig(
        config.head_log, config.head_log_named, config.checkpoint_key, None, config.interval_s
    )  # verify with this key's own public half
    checked = await _verify(settings, config, skip_unknown_keys=True)
    if not checked.ok or checked.report.head_seq == 0:
        return checked, None
    record = sign_checkpoint(signer, checked.report.head_seq, checked.report.head_mac)
    append_record(log_path, record, durable=True)
    return checked, record
