"""The audit chain's head, anchored outside the database: head log and signed checkpoints.

A chain of MACs (:mod:`shared.security.auditchain`) shows a changed, deleted or inserted
entry, but not its newest entries cut off, nor a chain rewritten by whoever holds the HMAC
key. Both show against heads kept elsewhere:

- the **head log**, one JSON line per commit that appended entries (``{"seq", "mac",
  "at"}``), appended by every service after the commit (``O_APPEND``, mode 0600). It belongs
  on another path than the database and the keys: another volume or host, append-only
  (``chattr +a``, or shipped to the log host). Its path is ``TELEMED_AUDIT_HEAD_LOG``
  (empty: none); by default ``audit-head.log`` beside the SQLite database, or in the
  workdir with PostgreSQL where the workdir is known (``telemed admin serve`` and the
  CLI);
- **checkpoints**: head log lines signed with an Ed25519 key kept apart from the HMAC key
  (``TELEMED_AUDIT_CHECKPOINT_KEY``, default ``keys/audit-checkpoint.pem``; the verifier
  needs only its public half, ``audit-checkpoint.pub`` beside it or
  ``TELEMED_AUDIT_CHECKPOINT_PUBLIC_KEY``). A service that can read the key signs one every
  ``TELEMED_AUDIT_CHECKPOINT_INTERVAL_S`` (300 s); ``telemed admin audit checkpoint``, run
  from cron by an account that alone holds the key, does the same without the services
  ever holding it. Whoever rewrites the chain with the HMAC key cannot re-sign them.

``telemed admin audit verify`` reads the head log (before the chain, so a head appended
meanwhile is in the chain it reads), verifies every signature, and checks every head
against the chain (:func:`shared.security.auditchain.verify_chain`); ``--expect-head
SEQ:MAC`` adds a head the operator kept, ``--max-checkpoint-age`` requires a recent
checkpoint.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey
from sqlalchemy.engine import make_url

from shared.errors import ConfigurationError
from shared.security.auditchain import Anchor

logger = logging.getLogger(__name__)

HEAD_LOG_FILE = "audit-head.log"
CHECKPOINT_KEY_FILE = "audit-checkpoint.pem"
PUBLIC_SUFFIX = ".pub"
DEFAULT_INTERVAL_S = 300.0
ENV_HEAD_LOG = "TELEMED_AUDIT_HEAD_LOG"
ENV_CHECKPOINT_KEY = "TELEMED_AUDIT_CHECKPOINT_KEY"
ENV_PUBLIC_KEY = "TELEMED_AUDIT_CHECKPOINT_PUBLIC_KEY"
ENV_INTERVAL = "TELEMED_AUDIT_CHECKPOINT_INTERVAL_S"
#: Signed messages start with this (domain separation from every other Ed25519 use).
CHECKPOINT_CONTEXT = b"telemed-audit-checkpoint/1\n"
_MAC = re.compile(r"^[0-9a-f]{64}$")


@dataclass(frozen=True)
class AnchorConfig:
    """Where the head log and the checkpoint keys are.

    Attributes
    ----------
    head_log : Path or None
        The head log; ``None``: none.
    head_log_named : bool
        Named by a setting or option (so a missing file is a problem, not a first start).
    checkpoint_key : Path or None
        The Ed25519 private key that signs checkpoints (used only if it exists).
    public_key : Path or None
        Its public half, for verifying (default: beside the private key).
    interval_s : float
        Seconds between a service's checkpoints (0: at every commit).
    """

    head_log: Path | None
    head_log_named: bool
    checkpoint_key: Path | None
    public_key: Path | None
    interval_s: float = DEFAULT_INTERVAL_S


def _sqlite_dir(database_url: str | None) -> Path | None:
    if not database_url:
        return None
    try:
        url = make_url(database_url)
    except Exception:  # an invalid URL fails elsewhere, loudly
        return None
    if not url.drivername.startswith("sqlite") or not url.database or url.database == ":memory:":
        return None
    return Path(url.database).resolve().parent


def anchor_config(
    database_url: str | None,
    workdir: Path | None = None,
    *,
    head_log: Path | None = None,
    checkpoint_key: Path | None = None,
    public_key: Path | None = None,
    environ: Mapping[str, str] | None = None,
) -> AnchorConfig:
    """Resolve the anchoring paths: options, then ``TELEMED_AUDIT_*``, then the defaults.

    Parameters
    ----------
    database_url : str or None
        The database (a SQLite file's folder is where the defaults live).
    workdir : Path, optional
        The workdir, where known (else ``TELEMED_WORKDIR``): the defaults with PostgreSQL.
    head_log, checkpoint_key, public_key : Path, optional
        Explicit paths (command-line options).
    environ : mapping, optional
        The environment (default ``os.environ``).
    """
    env = os.environ if environ is None else environ
    base = _sqlite_dir(database_url)
    if base is None:
        named_workdir = workdir or (
            Path(env["TELEMED_WORKDIR"]) if env.get("TELEMED_WORKDIR") else None
        )
        base = named_workdir.resolve() if named_workdir is not None else None
    named = head_log is not None or ENV_HEAD_LOG in env
    if head_log is None:
        if ENV_HEAD_LOG in env:
            head_log = Path(env[ENV_HEAD_LOG]) if env[ENV_HEAD_LOG].strip() else None
        elif base is not None:
            head_log = base / HEAD_LOG_FILE
    if checkpoint_key is None:
        if env.get(ENV_CHECKPOINT_KEY):
            checkpoint_key = Path(env[ENV_CHECKPOINT_KEY])
        elif base is not None:
            checkpoint_key = base / "keys" / CHECKPOINT_KEY_FILE
    if public_key is None:
        if env.get(ENV_PUBLIC_KEY):
            public_key = Path(env[ENV_PUBLIC_KEY])
        elif checkpoint_key is not None:
            public_key = checkpoint_key.with_suffix(PUBLIC_SUFFIX)
    try:
        interval = float(env.get(ENV_INTERVAL, DEFAULT_INTERVAL_S))
    except ValueError:
        raise ConfigurationError(f"{ENV_INTERVAL} must be a number of seconds") from None
    return AnchorConfig(head_log, named, checkpoint_key, public_key, max(0.0, interval))


# --- keys ---------------------------------------------------------------------------------


def key_id(public: Ed25519PublicKey) -> str:
    """A short name of a checkpoint key (16 hex digits of its raw public key's SHA-256)."""
    raw = public.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)
    return hashlib.sha256(raw).hexdigest()[:16]


def generate_checkpoint_key(path: Path) -> Ed25519PublicKey:
    """Create an Ed25519 checkpoint key at ``path`` (0600, never over an existing file) and
    its public half beside it (``.pub``); return the public key."""
    key = Ed25519PrivateKey.generate()
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption()
    )
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, pem)
    finally:
        os.close(fd)
    public = key.public_key()
    path.with_suffix(PUBLIC_SUFFIX).write_bytes(
        public.public_bytes(
            serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
        )
    )
    return public


def load_private_key(path: Path) -> Ed25519PrivateKey:
    """The checkpoint signing key at ``path``.

    Raises
    ------
    ConfigurationError
        Unreadable, or not an Ed25519 private key.
    """
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (OSError, ValueError, TypeError) as exc:
        raise ConfigurationError(f"cannot load the checkpoint key {path}: {exc}") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise ConfigurationError(f"{path} is not an Ed25519 private key")
    return key


def load_public_key(config: AnchorConfig) -> Ed25519PublicKey | None:
    """The checkpoint verifying key: the public file, else the private key's public half;
    ``None`` when neither exists."""
    if config.public_key is not None and config.public_key.exists():
        try:
            key = serialization.load_pem_public_key(config.public_key.read_bytes())
        except (OSError, ValueError) as exc:
            raise ConfigurationError(
                f"cannot load the checkpoint public key {config.public_key}: {exc}"
            ) from None
        if not isinstance(key, Ed25519PublicKey):
            raise ConfigurationError(f"{config.public_key} is not an Ed25519 public key")
        return key
    if config.checkpoint_key is not None and config.checkpoint_key.exists():
        return load_private_key(config.checkpoint_key).public_key()
    return None


# --- records ------------------------------------------------------------------------------


def _now_text() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def checkpoint_message(seq: int, mac: str, at: str) -> bytes:
    """The bytes a checkpoint's signature covers."""
    body = json.dumps({"at": at, "mac": mac, "seq": seq}, sort_keys=True, separators=(",", ":"))
    return CHECKPOINT_CONTEXT + body.encode()


def head_record(seq: int, mac: str, at: str | None = None) -> dict[str, Any]:
    """A head log line's content: entry ``seq`` had MAC ``mac`` at ``at``."""
    return {"seq": seq, "mac": mac, "at": at or _now_text()}


def sign_checkpoint(
    key: Ed25519PrivateKey, seq: int, mac: str, at: str | None = None
) -> dict[str, Any]:
    """A signed checkpoint of head ``(seq, mac)``: a head record plus ``key`` and ``sig``."""
    record = head_record(seq, mac, at)
    signature = key.sign(checkpoint_message(seq, mac, record["at"]))
    return {**record, "key": key_id(key.public_key()), "sig": signature.hex()}


def append_record(path: Path, record: Mapping[str, Any], *, durable: bool = False) -> None:
    """Append one JSON line to ``path`` (created 0600) in a single ``O_APPEND`` write, so
    processes appending to one log never interleave within a line."""
    line = (json.dumps(record, sort_keys=True, separators=(",", ":")) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o600)
    try:
        os.write(fd, line)
        if durable:
            os.fsync(fd)
    finally:
        os.close(fd)


def parse_expected_head(text: str) -> Anchor:
    """``SEQ:MAC`` (as ``verify`` prints ``head_seq`` and ``head_mac``) as an anchor.

    Raises
    ------
    ValueError
        Not ``SEQ:MAC`` with SEQ >= 1 and MAC 64 hex digits.
    """
    seq_text, _, mac = text.strip().partition(":")
    if not seq_text.isdigit() or int(seq_text) < 1 or not _MAC.match(mac.lower()):
        raise ValueError("expected SEQ:MAC, e.g. 1234:5f0e... (64 hex digits)")
    return Anchor(int(seq_text), mac.lower(), "--expect-head")


@dataclass
class HeadLogReport:
    """What :func:`read_head_log` found.

    Attributes
    ----------
    anchors : list of Anchor
        Every well-formed head (checkpoints with a valid signature included; those with a
        bad one are left out, and reported).
    problems : list of str
        Unreadable lines, bad or unverifiable signatures, a named log that is missing.
    warnings : list of str
        What weakens the check without being a defect (no log, no public key).
    entries, checkpoints, checkpoints_verified, checkpoint_problems : int
        Lines read, signed lines among them, those whose signature verifies, and those
        whose does not (or whose key is unknown).
    newest_checkpoint : datetime or None
        The time of the newest checkpoint that verifies.
    verified_heads : list of (Anchor, datetime)
        The checkpoints that verify, with their times.
    """

    anchors: list[Anchor] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    entries: int = 0
    checkpoints: int = 0
    checkpoints_verified: int = 0
    checkpoint_problems: int = 0
    newest_checkpoint: datetime | None = None
    verified_heads: list[tuple[Anchor, datetime]] = field(default_factory=list)


def _parse_time(value: Any) -> datetime | None:
    if not isinstance(value, str):
        return None
    try:
        moment = datetime.fromisoformat(value.replace("Z", "+00:00"))
    except ValueError:
        return None
    return moment if moment.tzinfo is not None else None


def read_head_log(
    config: AnchorConfig, public: Ed25519PublicKey | None, *, skip_unknown_keys: bool = False
) -> HeadLogReport:
    """Read and check the head log (signatures included); the chain is checked later
    against :attr:`HeadLogReport.anchors`.

    A checkpoint signed by another key than ``public`` is a problem (forged), unless
    ``skip_unknown_keys`` (signing with a new key: the old key's are only passed over).
    """
    report = HeadLogReport()
    path = config.head_log
    if path is None:
        report.warnings.append("no head log: a truncated or rewritten chain may go unnoticed")
        return report
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        if config.head_log_named:
            report.problems.append(f"head log {path} is missing (deleted, or never written)")
        else:
            report.warnings.append(f"no head log at {path} yet")
        return report
    except (OSError, UnicodeDecodeError) as exc:
        report.problems.append(f"head log {path} cannot be read: {exc}")
        return report
    kid = key_id(public) if public is not None else None
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        where = f"head log line {number}"
        try:
            record = json.loads(line)
            seq, mac = record["seq"], record["mac"]
            if not (isinstance(seq, int) and seq >= 1 and isinstance(mac, str) and _MAC.match(mac)):
                raise ValueError
        except (ValueError, KeyError, TypeError):
            report.problems.append(f"{where}: not a head record")
            continue
        report.entries += 1
        if "sig" not in record:
            report.anchors.append(Anchor(seq, mac, where))
            continue
        report.checkpoints += 1
        where = f"checkpoint at head log line {number}"
        if public is None:
            report.anchors.append(Anchor(seq, mac, where))  # its head still counts
            continue
        at = _parse_time(record.get("at"))
        if record.get("key") != kid:
            if skip_unknown_keys:
                report.warnings.append(f"{where}: another key's checkpoint, not checked")
                continue
            report.checkpoint_problems += 1
            report.problems.append(
                f"{where}: signed by an unknown key {record.get('key')!r}, not {kid} "
                "(signature not verifiable: forged, or a key not given to verify)"
            )
            continue
        try:
            if at is None:
                raise InvalidSignature
            public.verify(
                bytes.fromhex(str(record["sig"])), checkpoint_message(seq, mac, record["at"])
            )
        except (InvalidSignature, ValueError):
            report.checkpoint_problems += 1
            report.problems.append(f"{where}: signature does not verify (forged or altered)")
            continue
        anchor = Anchor(seq, mac, where)
        report.anchors.append(anchor)
        report.verified_heads.append((anchor, at))
        report.checkpoints_verified += 1
        if report.newest_checkpoint is None or at > report.newest_checkpoint:
            report.newest_checkpoint = at
    if report.checkpoints and public is None:
        report.warnings.append(
            f"{report.checkpoints} checkpoint(s) not verified: no checkpoint public key"
        )
    return report


# --- the services' writer -----------------------------------------------------------------


class HeadAnchor:
    """Appends each committed head to the head log, and a signed checkpoint every
    :attr:`AnchorConfig.interval_s` where the checkpoint key is readable.

    Failures are logged (once per kind), never raised: the commit has happened.
    """

    def __init__(self, config: AnchorConfig) -> None:
        self.config = config
        self._lock = threading.Lock()
        self._last_checkpoint = float("-inf")
        self._signer: Ed25519PrivateKey | None = None
        self._signer_checked = False
        self._failed: set[str] = set()
        if config.head_log is None:
            logger.warning(
                "audit head log is off: set %s (a path outside the database host) so a "
                "truncated or rewritten audit chain is found",
                ENV_HEAD_LOG,
            )

    def _signer_key(self) -> Ed25519PrivateKey | None:
        if not self._signer_checked:
            self._signer_checked = True
            path = self.config.checkpoint_key
            if path is not None and path.exists():
                try:
                    self._signer = load_private_key(path)
                except ConfigurationError as exc:
                    logger.error("audit checkpoints off: %s", exc)
        return self._signer

    def _once(self, kind: str, exc: BaseException) -> None:
        if kind not in self._failed:
            self._failed.add(kind)
            logger.error("audit %s not written to %s: %s", kind, self.config.head_log, exc)

    def record(self, seq: int, mac: str) -> None:
        """The head ``(seq, mac)`` was committed."""
        path = self.config.head_log
        if path is None:
            return
        with self._lock:
            try:
                append_record(path, head_record(seq, mac))
            except OSError as exc:
                self._once("head", exc)
                return
            now = time.monotonic()
            if now - self._last_checkpoint < self.config.interval_s:
                return
            signer = self._signer_key()
            if signer is None:
                return
            try:
                append_record(path, sign_checkpoint(signer, seq, mac), durable=True)
            except OSError as exc:
                self._once("checkpoint", exc)
                return
            self._last_checkpoint = now
