"""The audit chain's head anchored outside the database: truncation and rewrites are found.

Issue 13: deleting the newest entries, or rewriting the whole chain with ``keys/audit.key``,
verified clean. Now the services append each committed head to a head log (another path:
``TELEMED_AUDIT_HEAD_LOG``) and sign periodic checkpoints into it with an Ed25519 key kept
apart from the HMAC key; ``telemed admin audit verify`` checks the chain against both, and
against a head the operator kept (``--expect-head SEQ:MAC``).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from sqlalchemy import select, text, update

from admin.config import AdminSettings
from shared.db.audit import AuditEvent
from shared.db.engine import make_engine, make_sessionmaker
from shared.security.auditchain import CHAINED_FIELDS, chain_mac
from shared.security.keys import Keyring
from tests.admin.audit_helpers import execute, head_seq, verify
from tests.admin.world import World, ok
from tests.conftest import run_telemed


@pytest.fixture
def head_log(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """The head log on its own path (set before the service starts)."""
    path = tmp_path / "anchor" / "audit-head.log"
    path.parent.mkdir(mode=0o700)
    monkeypatch.setenv("TELEMED_AUDIT_HEAD_LOG", str(path))
    yield path


def _write_key(path: Path, key: Ed25519PrivateKey) -> None:
    path.parent.mkdir(mode=0o700, exist_ok=True)
    path.write_bytes(
        key.private_bytes(
            serialization.Encoding.PEM,
            serialization.PrivateFormat.PKCS8,
            serialization.NoEncryption(),
        )
    )
    path.with_suffix(".pub").write_bytes(
        key.public_key().public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        )
    )


@pytest.fixture
def checkpoint_key(
    head_log: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> Iterator[Path]:
    """An Ed25519 checkpoint key apart from ``keys/`` (the service signs every commit)."""
    path = tmp_path / "checkpoint-keys" / "audit-checkpoint.pem"
    _write_key(path, Ed25519PrivateKey.generate())
    monkeypatch.setenv("TELEMED_AUDIT_CHECKPOINT_KEY", str(path))
    monkeypatch.setenv("TELEMED_AUDIT_CHECKPOINT_INTERVAL_S", "0")
    yield path


def _log(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _write_log(path: Path, lines: list[dict[str, Any]]) -> None:
    path.write_text("".join(json.dumps(line) + "\n" for line in lines))


async def _rewrite_chain(settings: AdminSettings, seq: int, **changes: Any) -> None:
    """What an attacker holding ``keys/audit.key`` and the database can do: change entry
    ``seq`` and recompute every MAC from there on (a chain that verifies on its own)."""
    key = Keyring.load(settings.keys_dir).audit_key
    engine = make_engine(settings.resolved_database_url)
    try:
        async with make_sessionmaker(engine)() as db:
            if engine.dialect.name == "postgresql":
                await db.execute(text("SET LOCAL session_replication_role = replica"))
            else:
                await db.execute(text("DROP TRIGGER IF EXISTS audit_event_no_update"))
            events = (await db.scalars(select(AuditEvent).order_by(AuditEvent.seq))).all()
            prev = events[seq - 2].mac if seq > 1 else "0" * 64
            rows = [{n: getattr(e, n) for n in CHAINED_FIELDS} for e in events]
            for row in rows[seq - 1 :]:
                if row["seq"] == seq:
                    row.update(changes)
                mac = chain_mac(key, prev, row)
                await db.execute(
                    update(AuditEvent)
                    .where(AuditEvent.seq == row["seq"])
                    .values(
                        **{k: row[k] for k in changes if row["seq"] == seq}, prev_mac=prev, mac=mac
                    )
                )
                prev = mac
            await db.commit()
    finally:
        await engine.dispose()


async def _macs(settings: AdminSettings) -> dict[int, str]:
    engine = make_engine(settings.resolved_database_url)
    try:
        async with engine.connect() as conn:
            rows = await conn.execute(text("SELECT seq, mac FROM audit_event"))
            return {int(s): str(m) for s, m in rows}
    finally:
        await engine.dispose()


def _problems(report: dict[str, Any]) -> str:
    return "\n".join(report.get("problems", []))


async def test_tail_truncation_is_found_by_the_head_log(
    head_log: Path, world: World, settings: AdminSettings
) -> None:
    rc, report, stderr = verify(settings)
    assert rc == 0, stderr
    newest = await head_seq(settings)
    await execute(
        settings.resolved_database_url,
        f"DELETE FROM audit_event WHERE seq > {newest - 3}",
        bypass_triggers=True,
    )
    rc, report, stderr = verify(settings)
    assert rc == 3, stderr  # today: 0, the shortened chain verified clean
    assert "truncated" in _problems(report)
    assert stderr.strip().startswith("telemed: error: audit trail broken")
    # Every commit's head is in the log, the newest included.
    assert report["anchors"]["head_log_entries"] > 20
    assert max(line["seq"] for line in _log(head_log)) == newest


async def test_a_rewrite_with_the_hmac_key_is_found_by_the_head_log(
    head_log: Path, world: World, settings: AdminSettings
) -> None:
    await _rewrite_chain(settings, 5, outcome="denied")
    rc, report, stderr = verify(settings, "--head-log", str(head_log.parent / "none.log"))
    assert rc == 3  # a named head log that is missing is itself a problem
    rc, report, stderr = verify(settings)
    assert rc == 3, stderr
    assert "rewritten" in _problems(report)


async def test_expect_head_finds_truncation_and_rewrite(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    off = {"TELEMED_AUDIT_HEAD_LOG": ""}  # no head log: the kept head alone
    rc, report, stderr = verify(settings, env=off)
    assert rc == 0, stderr
    kept = f"{report['head_seq']}:{report['head_mac']}"
    await ok(await client.get("/visits", headers=world.headers["doc1"]))  # the trail grows
    rc, report, stderr = verify(settings, "--expect-head", kept, env=off)
    assert rc == 0 and report["ok"], stderr
    seq = int(kept.split(":")[0])
    await _rewrite_chain(settings, seq - 4, reason="rewritten by an attacker")
    rc, report, _ = verify(settings, env=off)
    assert rc == 0  # the chain alone verifies: the attacker has the key
    rc, report, stderr = verify(settings, "--expect-head", kept, env=off)
    assert rc == 3 and "rewritten" in _problems(report), stderr
    await execute(
        settings.resolved_database_url,
        f"DELETE FROM audit_event WHERE seq >= {seq - 4}",
        bypass_triggers=True,
    )
    rc, report, stderr = verify(settings, "--expect-head", kept, env=off)
    assert rc == 3 and "truncated" in _problems(report), stderr
    rc, _, stderr = verify(settings, "--expect-head", "12:not-a-mac", env=off)
    assert rc == 2 and "--expect-head" in stderr  # a usage error, not a verdict


async def test_signed_checkpoints_survive_a_rewritten_head_log(
    checkpoint_key: Path, head_log: Path, world: World, settings: AdminSettings
) -> None:
    rc, report, stderr = verify(settings)
    assert rc == 0, stderr
    assert report["anchors"]["checkpoints_verified"] > 0
    assert report["anchors"]["checkpoint_problems"] == 0
    signed = [line for line in _log(head_log) if "sig" in line]
    assert signed and all(set(line) >= {"seq", "mac", "at", "key", "sig"} for line in signed)
    # The attacker rewrites the chain with the HMAC key, then the head log to match it:
    # unsigned heads take the new MACs; signed checkpoints cannot be re-signed.
    await _rewrite_chain(settings, 3, actor_role="admin", reason="rewritten")
    macs = await _macs(settings)
    forged = []
    for line in _log(head_log):
        line["mac"] = macs[line["seq"]]
        forged.append(line)
    _write_log(head_log, forged)
    rc, report, stderr = verify(settings)
    assert rc == 3, stderr
    assert "signature" in _problems(report)
    # Dropping the checkpoints instead: none recent enough is a problem too.
    _write_log(head_log, [line for line in forged if "sig" not in line])
    rc, report, stderr = verify(settings, "--max-checkpoint-age", "3600")
    assert rc == 3 and "checkpoint" in _problems(report), stderr


async def test_a_checkpoint_signed_by_another_key_is_refused(
    checkpoint_key: Path, head_log: Path, world: World, settings: AdminSettings, tmp_path: Path
) -> None:
    other = tmp_path / "other" / "audit-checkpoint.pem"
    _write_key(other, Ed25519PrivateKey.generate())
    env = {"TELEMED_AUDIT_CHECKPOINT_KEY": str(other)}
    proc = run_telemed(
        "admin",
        "audit",
        "checkpoint",
        "--workdir",
        str(settings.workdir),
        env={**_env(settings), **env},
    )
    assert proc.returncode == 0, proc.stderr
    rc, report, stderr = verify(settings)  # verified with the configured key's public half
    assert rc == 3 and "signature" in _problems(report), stderr


async def test_checkpoint_command_signs_the_verified_head(
    head_log: Path, world: World, settings: AdminSettings, tmp_path: Path
) -> None:
    key = tmp_path / "cron-only" / "audit-checkpoint.pem"  # held by the checkpoint job only
    _write_key(key, Ed25519PrivateKey.generate())
    env = {**_env(settings), "TELEMED_AUDIT_CHECKPOINT_KEY": str(key)}
    proc = run_telemed("admin", "audit", "checkpoint", "--workdir", str(settings.workdir), env=env)
    assert proc.returncode == 0, proc.stderr
    made = json.loads(proc.stdout)
    assert made["seq"] == await head_seq(settings) and made["sig"]
    assert _log(head_log)[-1] == made
    # The verifier needs only the public half.
    key.unlink()
    rc, report, stderr = verify(
        settings, "--checkpoint-public-key", str(key.with_suffix(".pub")), env=env
    )
    assert rc == 0, stderr
    assert report["anchors"]["checkpoints_verified"] == 1
    # A broken chain is never signed.
    await execute(
        settings.resolved_database_url,
        "DELETE FROM audit_event WHERE seq = 4",
        bypass_triggers=True,
    )
    _write_key(key, Ed25519PrivateKey.generate())
    proc = run_telemed("admin", "audit", "checkpoint", "--workdir", str(settings.workdir), env=env)
    assert proc.returncode == 3
    assert _log(head_log)[-1] == made


def _env(settings: AdminSettings) -> dict[str, str]:
    import os

    return {**os.environ, "TELEMED_DATABASE_URL": settings.resolved_database_url}
