"""Backups of a hospital's file server: database, stored media, keys and audit anchor together.

A backup is only useful whole: the media objects are sealed under the key-encryption key, the
database names them (key, SHA-256) and holds the audit chain, the head log anchors that
chain. ``telemed server backup OUT`` writes all of them, consistent with each other, into
one folder (mode 0700, files 0600)::

    OUT/backup.json           plaintext header: format, backup id, time, database kind, the
                              scrypt salt and parameters, a key check
    OUT/manifest.tbk          sealed: every other file with its size and SHA-256, the
                              objects with their records, the database's parts, counts
    OUT/db/part-NNNN.tbk      sealed: the database (a SQLite image, or ``pg_dump`` custom
                              format), in parts of :data:`PART_BYTES`
    OUT/audit/head.log.tbk    sealed: the audit head log (when there is one)
    OUT/secrets/keys/*.tbk    sealed: the workdir's keys (token signing, audit MAC, KEK,
    OUT/secrets/tls/*.tbk     checkpoint key) and TLS material
    OUT/objects/KEY           the stored objects as stored (already sealed under the KEK)

Sealing is :func:`shared.security.envelope.seal` (AES-256-GCM) under a key derived from the
operator's passphrase (``TELEMED_BACKUP_PASSPHRASE``) with scrypt (n = 2^17, r = 8, p = 1),
each file bound to its path by the associated data ``telemed-backup/1 \\0 backup id \\0
path``. Nothing decrypted is written to disk by the backup; the folder is written as
``OUT.partial`` and renamed once whole, so an interrupted backup is never taken for one.

Consistency while visits are being ingested
-------------------------------------------
The ingest path puts an object before it inserts its ``media_segment`` row, and commits the
row before it acknowledges the units to the robot; objects are never rewritten. So the
backup (1) copies the head log, (2) takes one consistent snapshot of the database (SQLite's
online backup API; PostgreSQL: a ``REPEATABLE READ`` transaction whose exported snapshot
``pg_dump --snapshot`` reads, the rows queried in the same snapshot), and (3) copies exactly
the objects the snapshot's rows name (``media_segment``'s and ``radiology_instance``'s, the
latter written the same way: object first, then the row). Every unit acknowledged before
the snapshot is in it; units acknowledged later are still in the robot's spool, which
resends what a restored server does not hold. The head log, copied first, is never ahead of
the chain it anchors.

``telemed server restore BACKUP --workdir NEW`` checks the whole backup (the passphrase,
every file's size, SHA-256 and tag) before it writes anything, into an empty workdir and an
empty database of the backup's kind, then scrubs the restored store against the restored
records (:mod:`file_server.storage.scrub`).
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
import json
import os
import shutil
import sqlite3
import subprocess
import uuid
from collections.abc import AsyncIterator, Iterator
from contextlib import asynccontextmanager
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from cryptography.hazmat.primitives.kdf.scrypt import Scrypt
from sqlalchemy import text
from sqlalchemy.engine import URL, make_url

from file_server.config import FileServerSettings
from file_server.storage import BlobMissing, open_store
from file_server.storage.scrub import ObjectRecord, scrub
from shared.db.engine import make_engine, sqlite_file
from shared.errors import ConfigurationError, InputError, TelemedError
from shared.security.checkpoint import anchor_config
from shared.security.envelope import SealError, seal, unseal
from shared.security.keys import Keyring

FORMAT = "telemed-backup/1"
HEADER_FILE = "backup.json"
MANIFEST_FILE = "manifest.tbk"
PASSPHRASE_ENV = "TELEMED_BACKUP_PASSPHRASE"  # noqa: S105 (a variable name)
MIN_PASSPHRASE_CHARS = 12
#: Size of one sealed part of the database (bytes of plaintext).
PART_BYTES = 8 << 20
SCRYPT_N, SCRYPT_R, SCRYPT_P = 1 << 17, 8, 1
#: scrypt parameters a header may ask for at most (a bound on a damaged header's work).
MAX_SCRYPT_N = 1 << 20
_KEY_CHECK = b"telemed-backup key check"
#: The workdir's folders of secrets that a backup carries.
SECRET_DIRS = ("keys", "tls")
_PG_DRIVERS = ("postgresql", "postgresql+asyncpg")


class BackupDamaged(TelemedError):
    """The backup is incomplete, altered, or not opened by this passphrase."""

    exit_code = 3
    title = "Backup damaged"
    slug = "backup-damaged"


class BackupIncomplete(TelemedError):
    """Objects the database names were missing from the store when the backup was taken."""

    exit_code = 3
    title = "Backup incomplete"
    slug = "backup-incomplete"


# --- sealing --------------------------------------------------------------------------------


def passphrase_from_env(environ: dict[str, str] | None = None) -> str:
    """The backup passphrase from ``TELEMED_BACKUP_PASSPHRASE`` (never a command-line option).

    Raises
    ------
    ConfigurationError
        If it is unset or shorter than :data:`MIN_PASSPHRASE_CHARS` characters.
    """
    value = (os.environ if environ is None else environ).get(PASSPHRASE_ENV, "")
    if len(value) < MIN_PASSPHRASE_CHARS:
        raise ConfigurationError(
            f"set {PASSPHRASE_ENV} to the backup passphrase "
            f"(at least {MIN_PASSPHRASE_CHARS} characters)"
        )
    return value


def _derive(passphrase: str, salt: bytes, n: int, r: int, p: int) -> bytes:
    return Scrypt(salt=salt, length=32, n=n, r=r, p=p).derive(passphrase.encode("utf-8"))


def _context(backup_id: str, path: str) -> bytes:
    return b"\0".join((FORMAT.encode(), backup_id.encode(), path.encode()))


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


class _Writer:
    """Writes the backup's files under one key, each sealed and listed for the manifest."""

    def __init__(self, root: Path, key: bytes, backup_id: str) -> None:
        self.root, self.key, self.backup_id = root, key, backup_id
        self.files: list[dict[str, Any]] = []

    def write(self, path: str, data: bytes, *, sealed: bool = True) -> None:
        blob = seal(self.key, data, _context(self.backup_id, path)) if sealed else data
        _write_private(self.root / path, blob)
        self.files.append({"path": path, "size": len(blob), "sha256": _sha256(blob)})


# --- what a backup reads ---------------------------------------------------------------------


@dataclass(frozen=True)
class _Snapshot:
    kind: str
    parts: list[bytes] | None
    records: list[ObjectRecord]


def _is_postgres(url: str) -> bool:
    return make_url(url).drivername in _PG_DRIVERS


def _libpq(url: str) -> tuple[str, dict[str, str]]:
    """The libpq URI of a SQLAlchemy PostgreSQL URL (password handed over in the environment)."""
    parsed: URL = make_url(url)
    env = dict(os.environ)
    if parsed.password:
        env["PGPASSWORD"] = parsed.password
    query = {k: v for k, v in parsed.query.items() if k in ("sslmode", "sslrootcert")}
    if "ssl" in parsed.query and "sslmode" not in query:
        query["sslmode"] = str(parsed.query["ssl"])
    uri = parsed.set(drivername="postgresql", password=None, query=query)
    return uri.render_as_string(hide_password=False), env


#: Every stored object with the ids it is sealed under: the visits' segments and the
#: patients' radiology files (sealed with the patient's id in the visit's place).
_RECORDS_SQL = (
    "SELECT id, encounter_id, storage_key, sha256, size_bytes FROM media_segment "
    "UNION ALL SELECT id, patient_id, storage_key, sha256, size_bytes FROM radiology_instance"
)


def _records(rows: Any) -> list[ObjectRecord]:
    return [
        ObjectRecord(
            str(key), str(uuid.UUID(str(oid))), str(uuid.UUID(str(vid))), str(sha), int(size)
        )
        for oid, vid, key, sha, size in rows
    ]


def _sqlite_snapshot(path: Path) -> _Snapshot:
    if not path.exists():
        raise ConfigurationError(f"the database {path} does not exist")
    source = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    copy = sqlite3.connect(":memory:")
    try:
        source.backup(copy)  # SQLite's online backup API: one consistent image
        records = _records(copy.execute(_RECORDS_SQL).fetchall())
        image = copy.serialize()
    finally:
        copy.close()
        source.close()
    parts = [image[i : i + PART_BYTES] for i in range(0, len(image), PART_BYTES)] or [b""]
    return _Snapshot("sqlite", parts, records)


@asynccontextmanager
async def _pg_snapshot(url: str) -> AsyncIterator[tuple[str, list[ObjectRecord]]]:
    """An exported PostgreSQL snapshot (held open) and the object records as it sees them."""
    engine = make_engine(url)
    try:
        async with engine.connect() as conn:
            conn = await conn.execution_options(isolation_level="REPEATABLE READ")
            async with conn.begin():
                snapshot = str((await conn.execute(text("SELECT pg_export_snapshot()"))).scalar())
                rows = (await conn.execute(text(_RECORDS_SQL))).all()
                yield snapshot, _records(rows)
    finally:
        await engine.dispose()


def _pg_dump(url: str, snapshot: str, writer: _Writer) -> list[str]:
    """Run ``pg_dump`` in ``snapshot``, sealing its output in parts as it comes."""
    if shutil.which("pg_dump") is None:
        raise ConfigurationError("pg_dump is not installed (apt-get install postgresql-client)")
    uri, env = _libpq(url)
    cmd = ["pg_dump", "--format=custom", "--no-owner", "--no-privileges",
           f"--snapshot={snapshot}", f"--dbname={uri}"]  # fmt: skip
    proc = subprocess.Popen(  # noqa: S603 (pg_dump, our arguments)
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )
    assert proc.stdout is not None and proc.stderr is not None
    paths: list[str] = []
    while chunk := proc.stdout.read(PART_BYTES):
        paths.append(f"db/part-{len(paths):04d}.tbk")
        writer.write(paths[-1], chunk)
    err = proc.stderr.read().decode("utf-8", "replace").strip()
    if proc.wait() != 0:
        raise ConfigurationError(
            f"pg_dump failed: {err.splitlines()[-1] if err else proc.returncode}"
        )
    return paths


# --- backup ----------------------------------------------------------------------------------


def _iter_secrets(workdir: Path) -> Iterator[tuple[str, Path]]:
    for folder in SECRET_DIRS:
        base = workdir / folder
        if base.is_dir():
            for path in sorted(p for p in base.rglob("*") if p.is_file()):
                yield f"secrets/{path.relative_to(workdir).as_posix()}.tbk", path


def _new_folder(out: Path) -> Path:
    """``OUT.partial``, created empty (a leftover of an interrupted backup is removed)."""
    if out.exists():
        raise InputError(f"{out} already exists: name a new folder for the backup")
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)
    partial.mkdir(mode=0o700, parents=True)
    return partial


async def take_backup(settings: FileServerSettings, out: Path, passphrase: str) -> dict[str, Any]:
    """Write a backup of the file server's database, store, keys and head log to ``out``.

    Parameters
    ----------
    settings : FileServerSettings
        The running installation's settings (database, storage, workdir).
    out : Path
        The backup folder to create; it must not exist.
    passphrase : str
        The passphrase the backup's key is derived from.

    Returns
    -------
    dict
        A summary: backup id, database kind, objects and their bytes, files, missing keys.

    Raises
    ------
    InputError
        If ``out`` exists.
    BackupIncomplete
        After writing the backup, if objects the database names were missing from the store.
    """
    partial = _new_folder(out)
    backup_id = str(uuid.uuid4())
    salt = os.urandom(16)
    key = _derive(passphrase, salt, SCRYPT_N, SCRYPT_R, SCRYPT_P)
    writer = _Writer(partial, key, backup_id)
    db_url = settings.resolved_database_url
    # (1) the head log first: it may only lag behind the chain the snapshot holds.
    head_log = anchor_config(db_url, settings.workdir).head_log
    head_path = None
    if head_log is not None and head_log.exists():
        head_path = "audit/head.log.tbk"
        writer.write(head_path, head_log.read_bytes())
    for path, source in _iter_secrets(settings.workdir):
        writer.write(path, source.read_bytes())
    # (2) one consistent database snapshot, (3) the objects its rows name.
    if _is_postgres(db_url):
        kind = "postgresql"
        async with _pg_snapshot(db_url) as (snapshot, records):
            parts = await asyncio.to_thread(_pg_dump, db_url, snapshot, writer)
    else:
        sqlite_path = sqlite_file(db_url)
        if sqlite_path is None:
            raise ConfigurationError("an in-memory database cannot be backed up")
        snap = _sqlite_snapshot(sqlite_path)
        kind, records, parts = snap.kind, snap.records, []
        for i, part in enumerate(snap.parts or []):
            parts.append(f"db/part-{i:04d}.tbk")
            writer.write(parts[-1], part)
    objects, missing, stored_bytes = [], [], 0
    store = open_store(settings.resolved_storage)
    try:
        for rec in records:
            try:
                data = await store.get(rec.key)
            except BlobMissing:
                missing.append(rec.key)
                continue
            writer.write(f"objects/{rec.key}", data, sealed=False)
            stored_bytes += len(data)
            objects.append(rec.key)
    finally:
        await store.aclose()
    created = datetime.now(UTC).isoformat(timespec="seconds")
    header = {"format": FORMAT, "backup_id": backup_id, "created_at": created,
              "database": kind,
              "kdf": {"name": "scrypt", "salt": base64.b64encode(salt).decode(),
                      "n": SCRYPT_N, "r": SCRYPT_R, "p": SCRYPT_P},
              "key_check": base64.b64encode(
                  seal(key, _KEY_CHECK, _context(backup_id, HEADER_FILE))).decode()}  # fmt: skip
    manifest = {"header": header, "files": writer.files, "database": {"kind": kind, "parts": parts},
                "head_log": head_path, "objects": objects, "missing": missing}  # fmt: skip
    manifest_writer = _Writer(partial, key, backup_id)
    manifest_writer.write(MANIFEST_FILE, json.dumps(manifest).encode())
    manifest_writer.write(HEADER_FILE, json.dumps(header, indent=2).encode() + b"\n", sealed=False)
    partial.rename(out)
    summary = {"backup": str(out), "backup_id": backup_id, "created_at": created,
               "database": kind, "objects": len(objects), "object_bytes": stored_bytes,
               "files": len(writer.files) + 2, "missing": missing}  # fmt: skip
    if missing:
        raise BackupIncomplete(
            f"backup written to {out}, but {len(missing)} object(s) the database names were "
            "missing from the store (run `telemed server scrub`)"
        )
    return summary


# --- restore ---------------------------------------------------------------------------------


def _damaged(message: str) -> BackupDamaged:
    return BackupDamaged(f"the backup is damaged: {message}")


def _read_header(backup: Path) -> dict[str, Any]:
    try:
        header = json.loads((backup / HEADER_FILE).read_text())
    except FileNotFoundError:
        raise InputError(f"{backup} is not a backup (no {HEADER_FILE})") from None
    except (OSError, ValueError) as exc:
        raise _damaged(f"{HEADER_FILE} is not JSON ({exc.__class__.__name__})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise _damaged(f"{HEADER_FILE} is not a {FORMAT} header")
    return header


def _open_key(header: dict[str, Any], passphrase: str) -> bytes:
    try:
        kdf = header["kdf"]
        salt = base64.b64decode(kdf["salt"], validate=True)
        n, r, p = int(kdf["n"]), int(kdf["r"]), int(kdf["p"])
        check = base64.b64decode(header["key_check"], validate=True)
        backup_id = str(uuid.UUID(str(header["backup_id"])))
    except (KeyError, TypeError, ValueError):
        raise _damaged(f"{HEADER_FILE} lacks or garbles its key fields") from None
    if kdf.get("name") != "scrypt" or not (2 <= n <= MAX_SCRYPT_N and n & (n - 1) == 0) \
            or not (1 <= r <= 32 and 1 <= p <= 16) or len(salt) < 16:  # fmt: skip
        raise _damaged(f"{HEADER_FILE} has unusable scrypt parameters")
    key = _derive(passphrase, salt, n, r, p)
    try:
        if unseal(key, check, _context(backup_id, HEADER_FILE)) != _KEY_CHECK:
            raise SealError("key check")
    except SealError:
        raise BackupDamaged(
            f"the passphrase does not open this backup ({PASSPHRASE_ENV})"
        ) from None
    return key


class _Reader:
    """Reads and checks a backup's files against its manifest."""

    def __init__(self, root: Path, key: bytes, backup_id: str) -> None:
        self.root, self.key, self.backup_id = root, key, backup_id
        self.expected: dict[str, dict[str, Any]] = {}

    def raw(self, path: str) -> bytes:
        entry = self.expected.get(path)
        if entry is None:
            raise _damaged(f"{path} is not in the manifest")
        try:
            data = (self.root / path).read_bytes()
        except OSError:
            raise _damaged(f"{path} is missing") from None
        if len(data) != entry["size"] or _sha256(data) != entry["sha256"]:
            raise _damaged(f"{path} differs from the manifest (size or SHA-256)")
        return data

    def open(self, path: str, data: bytes | None = None) -> bytes:
        blob = self.raw(path) if data is None else data
        try:
            return unseal(self.key, blob, _context(self.backup_id, path))
        except SealError:
            raise _damaged(f"{path} fails authentication") from None


def _read_manifest(
    backup: Path, key: bytes, header: dict[str, Any]
) -> tuple[_Reader, dict[str, Any]]:
    reader = _Reader(backup, key, str(header["backup_id"]))
    try:
        blob = (backup / MANIFEST_FILE).read_bytes()
    except OSError:
        raise _damaged(f"{MANIFEST_FILE} is missing") from None
    try:
        manifest = json.loads(reader.open(MANIFEST_FILE, blob))
        reader.expected = {str(f["path"]): f for f in manifest["files"]}
        objects = [str(k) for k in manifest["objects"]]
        parts = [str(p) for p in manifest["database"]["parts"]]
    except (KeyError, TypeError, ValueError):
        raise _damaged(f"{MANIFEST_FILE} is not a backup manifest") from None
    if manifest.get("header") != header:
        raise _damaged(f"{HEADER_FILE} differs from the copy in the manifest")
    listed = set(reader.expected) | {MANIFEST_FILE, HEADER_FILE}
    present = {p.relative_to(backup).as_posix() for p in backup.rglob("*") if p.is_file()}
    if extra := sorted(present - listed):
        raise _damaged(f"{extra[0]} is not in the manifest ({len(extra)} such file(s))")
    manifest["objects"], manifest["database"]["parts"] = objects, parts
    return reader, manifest


def _check_target(settings: FileServerSettings, kind: str) -> None:
    workdir = settings.workdir
    if workdir.exists() and any(workdir.iterdir()):
        raise InputError(f"{workdir} is not empty: restore into a new, empty workdir")
    target_kind = "postgresql" if _is_postgres(settings.resolved_database_url) else "sqlite"
    if target_kind != kind:
        raise InputError(
            f"the backup holds a {kind} database, the target is {target_kind} "
            "(set TELEMED_DATABASE_URL to match)"
        )


async def _pg_is_empty(url: str) -> bool:
    engine = make_engine(url)
    try:
        async with engine.connect() as conn:
            sql = "SELECT count(*) FROM information_schema.tables WHERE table_schema = 'public'"
            return int((await conn.execute(text(sql))).scalar() or 0) == 0
    finally:
        await engine.dispose()


def _pg_restore(url: str, reader: _Reader, parts: list[str]) -> None:
    if shutil.which("pg_restore") is None:
        raise ConfigurationError("pg_restore is not installed (apt-get install postgresql-client)")
    uri, env = _libpq(url)
    cmd = ["pg_restore", "--no-owner", "--no-privileges", "--exit-on-error",
           "--single-transaction", f"--dbname={uri}"]  # fmt: skip
    proc = subprocess.Popen(  # noqa: S603 (pg_restore, our arguments)
        cmd, stdin=subprocess.PIPE, stderr=subprocess.PIPE, env=env
    )
    assert proc.stdin is not None and proc.stderr is not None
    try:
        for path in parts:
            proc.stdin.write(reader.open(path))
    finally:
        proc.stdin.close()
    err = proc.stderr.read().decode("utf-8", "replace").strip()
    if proc.wait() != 0:
        raise ConfigurationError(
            f"pg_restore failed: {err.splitlines()[-1] if err else proc.returncode}"
        )


def _write_private(path: Path, data: bytes) -> None:
    """Write a new file of mode 0600 (durably), its missing folders of mode 0700."""
    missing = [p for p in reversed(path.parents) if not p.exists()]
    for folder in missing:
        folder.mkdir(mode=0o700)
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


async def restore_backup(
    backup: Path, settings: FileServerSettings, passphrase: str
) -> dict[str, Any]:
    """Restore a backup into the (empty) workdir, database and store of ``settings``.

    Every file is checked before anything is written; the restored store is then scrubbed
    against the restored records.

    Returns
    -------
    dict
        The backup's id and time, what was restored, and the scrub's report.

    Raises
    ------
    BackupDamaged
        For a wrong passphrase or any missing, extra, altered or unauthenticated file.
    InputError
        If the target workdir is not empty, or the target database's kind differs.
    """
    header = _read_header(backup)
    kind = str(header.get("database"))
    _check_target(settings, kind)
    key = _open_key(header, passphrase)
    reader, manifest = _read_manifest(backup, key, header)
    # Check everything before writing anything.
    for path in reader.expected:
        data = reader.raw(path)
        if not path.startswith("objects/"):
            reader.open(path, data)
    db_url = settings.resolved_database_url
    if kind == "postgresql" and not await _pg_is_empty(db_url):
        raise InputError("the target PostgreSQL database is not empty: restore into a new one")
    workdir = settings.workdir
    workdir.mkdir(mode=0o700, parents=True, exist_ok=True)
    for path in reader.expected:
        if path.startswith("secrets/"):
            _write_private(workdir / path.removeprefix("secrets/").removesuffix(".tbk"),
                           reader.open(path))  # fmt: skip
    parts = manifest["database"]["parts"]
    if kind == "postgresql":
        await asyncio.to_thread(_pg_restore, db_url, reader, parts)
    else:
        target = sqlite_file(db_url)
        if target is None:
            raise InputError("the target database must be a SQLite file")
        if target.exists():
            raise InputError(f"{target} exists: restore into a new database file")
        _write_private(target, b"".join(reader.open(p) for p in parts))
    head_log = anchor_config(db_url, workdir).head_log
    if manifest.get("head_log") and head_log is not None:
        _write_private(head_log, reader.open(str(manifest["head_log"])))
    store = open_store(settings.resolved_storage)
    try:
        for obj in manifest["objects"]:
            await store.put(obj, reader.raw(f"objects/{obj}"))
        records = await _restored_records(db_url)
        kek = Keyring.load(workdir / "keys").kek
        report = (await scrub(store, kek, records)).as_json()
    finally:
        await store.aclose()
    return {"restored": str(workdir), "backup_id": header["backup_id"],
            "created_at": header.get("created_at"), "database": kind,
            "objects": len(manifest["objects"]), "scrub": report}  # fmt: skip


async def _restored_records(url: str) -> list[ObjectRecord]:
    engine = make_engine(url)
    try:
        async with engine.connect() as conn:
            return _records((await conn.execute(text(_RECORDS_SQL))).all())
    finally:
        await engine.dispose()
