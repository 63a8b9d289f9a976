"""The robot's local spool: every encoded unit and measurement kept until the server has it.

A SQLite database (WAL, ``synchronous=FULL``: a write is on disk when the call returns)
in a 0700 directory, its files 0600. Payloads are sealed with AES-256-GCM under a key
derived from the robot's device key (HKDF-SHA256, info ``b"telemed robot spool v1"``),
a fresh 96-bit nonce each; the associated data binds each payload to its place (capture,
stream, index, key flag, capture time for a unit; capture, kind, id for a record), so a
payload moved to another row or a row's metadata changed fails to open.

Captures and visits: the robot starts capturing before the server has opened the visit,
so units are filed under a local *capture id*; :meth:`Spool.bind` ties the capture to the
visit id once it arrives (the capture id is what the associated data binds: it is known at
the first write and never changes).

Acknowledged units lose their payload but keep their metadata row (index, capture time,
key flag, SHA-256), which :meth:`Spool.manifest` lists for the server.

Size: :meth:`Spool.used_bytes` counts the sealed payloads held (what acknowledgement
frees), not SQLite's page overhead.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import re
import secrets
import sqlite3
import struct
import threading
import time
from collections.abc import Iterable, Iterator, Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives import hashes
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.hkdf import HKDF

from robot_client.pipeline import EncodedUnit
from shared.errors import TelemedError

log = logging.getLogger(__name__)

HKDF_INFO = b"telemed robot spool v1"
DB_NAME = "spool.sqlite3"
NEAR_FULL = 0.9
_NONCE = 12
_KEY_CHECK = b"telemed robot spool key check"

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (name TEXT PRIMARY KEY, value BLOB NOT NULL);
CREATE TABLE IF NOT EXISTS captures (
    capture_id TEXT PRIMARY KEY,
    visit_id TEXT UNIQUE,
    created_at REAL NOT NULL
);
CREATE TABLE IF NOT EXISTS units (
    capture_id TEXT NOT NULL REFERENCES captures(capture_id),
    stream TEXT NOT NULL,
    idx INTEGER NOT NULL,
    captured_at REAL NOT NULL,
    key INTEGER NOT NULL,
    sha256 BLOB NOT NULL,
    size INTEGER NOT NULL,
    payload BLOB,
    acked_at REAL,
    PRIMARY KEY (capture_id, stream, idx)
) WITHOUT ROWID;
CREATE INDEX IF NOT EXISTS units_pending ON units (capture_id, stream, idx)
    WHERE payload IS NOT NULL;
CREATE TABLE IF NOT EXISTS records (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    capture_id TEXT NOT NULL REFERENCES captures(capture_id),
    kind TEXT NOT NULL,
    created_at REAL NOT NULL,
    payload BLOB,
    acked_at REAL
);
"""


class SpoolError(TelemedError):
    """The spool cannot do what was asked (the message says why)."""

    title = "Spool error"
    slug = "spool"


class SpoolFull(SpoolError):
    """Storing the unit would take the spool past its size bound."""

    slug = "spool-full"


class SpoolTampered(SpoolError):
    """A payload failed authentication or its SHA-256 (changed on disk, or the wrong key)."""

    slug = "spool-tampered"


def _text(value: str) -> bytes:
    data = value.encode("utf-8")
    return struct.pack(">H", len(data)) + data


def _unit_aad(capture_id: str, stream: str, index: int, key: bool, captured_at: float) -> bytes:
    return (
        b"unit\0" + _text(capture_id) + _text(stream) + struct.pack(">q?d", index, key, captured_at)
    )


def _record_aad(capture_id: str, kind: str, record_id: int) -> bytes:
    return b"record\0" + _text(capture_id) + _text(kind) + struct.pack(">q", record_id)


def _iso(t: float) -> str:
    """ISO-8601 UTC with microseconds and ``Z``."""
    stamp = datetime.fromtimestamp(t, UTC).isoformat(timespec="microseconds")
    return stamp.replace("+00:00", "Z")


def _stream_order(stream: str) -> tuple[str, int, str]:
    """camera-1 < camera-2 < ... < camera-10; other names after, alphabetically."""
    m = re.fullmatch(r"(.*?)-(\d+)", stream)
    return (m.group(1), int(m.group(2)), "") if m else (stream, -1, stream)


class Spool:
    """The encrypted, durable spool (see the module docstring).

    Parameters
    ----------
    path : Path
        The spool's directory (created 0700; the database is ``path / "spool.sqlite3"``).
    device_key : bytes
        The robot's 32-byte device key.
    max_bytes : int
        Bound on the sealed payloads held, bytes (default 2 GiB).

    Raises
    ------
    SpoolError
        The key is not 32 bytes, or it is not the key the spool was created with.

    Notes
    -----
    One connection, serialised by a lock: safe to call from the event loop's worker
    threads. Each write commits (and so reaches the disk) before it returns.
    """

    def __init__(self, path: Path, device_key: bytes, max_bytes: int = 2 << 30) -> None:
        if len(device_key) != 32:
            raise SpoolError(f"the device key must be 32 bytes, not {len(device_key)}")
        key = HKDF(algorithm=hashes.SHA256(), length=32, salt=None, info=HKDF_INFO).derive(
            device_key
        )
        self._setup(Path(path), AESGCM(key), max_bytes)

    @classmethod
    def open_metadata(cls, path: Path) -> Spool:
        """An existing spool opened without the device key: manifests, pending lists,
        visits and acknowledgements work; payloads stay sealed (loading one, or storing,
        raises :class:`SpoolError`)."""
        if not (Path(path) / DB_NAME).is_file():
            raise SpoolError(f"{path} holds no spool")
        spool = cls.__new__(cls)
        spool._setup(Path(path), None, 2 << 30)
        return spool

    def _setup(self, path: Path, aead: AESGCM | None, max_bytes: int) -> None:
        if max_bytes <= 0:
            raise SpoolError("max_bytes must be positive")
        self.path = path
        self.max_bytes = max_bytes
        self.path.mkdir(mode=0o700, parents=True, exist_ok=True)
        os.chmod(self.path, 0o700)
        self.db_path = self.path / DB_NAME
        fd = os.open(self.db_path, os.O_RDWR | os.O_CREAT, 0o600)
        os.close(fd)
        os.chmod(self.db_path, 0o600)
        self._aead = aead
        self._lock = threading.Lock()
        self._db = sqlite3.connect(self.db_path, check_same_thread=False, isolation_level=None)
        try:
            self._db.execute("PRAGMA journal_mode=WAL")
            self._db.execute("PRAGMA synchronous=FULL")
            self._db.execute("PRAGMA foreign_keys=ON")
            self._db.executescript(_SCHEMA)
            if aead is not None:
                self._check_key()
            for suffix in ("-wal", "-shm"):
                side = self.db_path.with_name(DB_NAME + suffix)
                if side.exists():
                    os.chmod(side, 0o600)
            row = self._db.execute(
                "SELECT COALESCE(SUM(LENGTH(payload)), 0) FROM units WHERE payload IS NOT NULL"
            ).fetchone()
            rec = self._db.execute(
                "SELECT COALESCE(SUM(LENGTH(payload)), 0) FROM records WHERE payload IS NOT NULL"
            ).fetchone()
        except BaseException:
            self._db.close()
            raise
        self._used = int(row[0]) + int(rec[0])
        self._warned = False

    # -- plumbing

    def _need_key(self) -> AESGCM:
        if self._aead is None:
            raise SpoolError(f"the spool {self.path} was opened without its key (metadata only)")
        return self._aead

    def _seal(self, plaintext: bytes, aad: bytes) -> bytes:
        nonce = secrets.token_bytes(_NONCE)
        return nonce + self._need_key().encrypt(nonce, plaintext, aad)

    def _open(self, sealed: bytes, aad: bytes, what: str) -> bytes:
        aead = self._need_key()
        try:
            return aead.decrypt(sealed[:_NONCE], sealed[_NONCE:], aad)
        except InvalidTag:
            raise SpoolTampered(f"{what} fails authentication: tampered with") from None

    def _check_key(self) -> None:
        row = self._db.execute("SELECT value FROM meta WHERE name = 'key_check'").fetchone()
        if row is None:
            sealed = self._seal(_KEY_CHECK, b"key check")
            self._db.execute("INSERT INTO meta VALUES ('key_check', ?)", (sealed,))
            return
        try:
            ok = self._open(bytes(row[0]), b"key check", "the key check") == _KEY_CHECK
        except SpoolTampered:
            ok = False
        if not ok:
            raise SpoolError(f"the spool {self.path} was created with another device key")

    def close(self) -> None:
        """Close the database (the spool stays on disk)."""
        with self._lock:
            self._db.close()

    def __enter__(self) -> Spool:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _capture(self, capture_id: str) -> None:
        if not capture_id:
            raise SpoolError("a capture id must not be empty")
        self._db.execute(
            "INSERT OR IGNORE INTO captures (capture_id, created_at) VALUES (?, ?)",
            (capture_id, time.time()),
        )

    def _grow(self, size: int) -> None:
        if self._used + size > self.max_bytes:
            raise SpoolFull(
                f"the spool holds {self._used} of {self.max_bytes} bytes: no room for {size} "
                "more until the server acknowledges"
            )
        self._used += size
        self._watch()

    # -- size

    def used_bytes(self) -> int:
        """Sealed payload bytes held (units and records not yet acknowledged)."""
        return self._used

    @property
    def near_full(self) -> bool:
        """At least 90 % of ``max_bytes`` used (a warning is logged once per crossing)."""
        return self._watch()

    def _watch(self) -> bool:
        full = self._used >= NEAR_FULL * self.max_bytes
        if full and not self._warned:
            log.warning(
                "robot spool %s is %.0f %% full (%d of %d bytes)",
                self.path,
                100.0 * self._used / self.max_bytes,
                self._used,
                self.max_bytes,
            )
        self._warned = full
        return full

    # -- units

    def put_unit(self, capture_id: str, unit: EncodedUnit) -> None:
        """Keep ``unit`` until acknowledged; durable when this returns (see :meth:`put_units`)."""
        self.put_units(capture_id, [unit])

    def put_units(self, capture_id: str, units: Sequence[EncodedUnit]) -> None:
        """Keep ``units`` until acknowledged, in one transaction (one sync to disk); durable
        when this returns. Thread-safe: the daemon calls it from a worker thread.

        Idempotent on (capture, stream, index): the same unit again is a no-op (also after
        it was acknowledged).

        Raises
        ------
        SpoolFull
            No room under ``max_bytes``.
        SpoolError
            A *different* unit is already filed under that (capture, stream, index).
        """
        self._need_key()
        with self._lock:
            rows = []
            for unit in units:
                digest = hashlib.sha256(unit.data).digest()
                row = self._db.execute(
                    "SELECT sha256 FROM units WHERE capture_id = ? AND stream = ? AND idx = ?",
                    (capture_id, unit.stream, unit.index),
                ).fetchone()
                if row is not None:
                    if bytes(row[0]) != digest:
                        raise SpoolError(
                            f"{capture_id}/{unit.stream}/{unit.index} already holds another unit"
                        )
                    continue
                aad = _unit_aad(capture_id, unit.stream, unit.index, unit.key, unit.captured_at)
                sealed = self._seal(unit.data, aad)
                rows.append((capture_id, unit.stream, unit.index, unit.captured_at,
                             int(unit.key), digest, len(unit.data), sealed))  # fmt: skip
            if not rows:
                return
            size = sum(len(r[-1]) for r in rows)
            self._grow(size)
            try:
                self._db.execute("BEGIN IMMEDIATE")
                self._capture(capture_id)
                self._db.executemany(
                    "INSERT INTO units (capture_id, stream, idx, captured_at, key, sha256, size,"
                    " payload) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                    rows,
                )
                self._db.execute("COMMIT")
            except BaseException:
                self._used -= size
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise

    def acknowledge(self, capture_id: str, stream: str, indices: Iterable[int]) -> int:
        """The server holds these units: drop their payloads (the metadata stays for the
        manifest). Returns how many were newly acknowledged (unknown or already
        acknowledged indices count 0)."""
        wanted = sorted({int(i) for i in indices})
        if not wanted:
            return 0
        now = time.time()
        count = freed = 0
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                for start in range(0, len(wanted), 500):
                    chunk = wanted[start : start + 500]
                    marks = ",".join("?" * len(chunk))
                    where = (
                        f"capture_id = ? AND stream = ? AND idx IN ({marks}) "
                        "AND payload IS NOT NULL"
                    )
                    args = (capture_id, stream, *chunk)
                    (size,) = self._db.execute(
                        f"SELECT COALESCE(SUM(LENGTH(payload)), 0) FROM units WHERE {where}",  # noqa: S608
                        args,
                    ).fetchone()
                    cur = self._db.execute(
                        f"UPDATE units SET payload = NULL, acked_at = ? WHERE {where}",  # noqa: S608
                        (now, *args),
                    )
                    count += cur.rowcount
                    freed += int(size)
                self._db.execute("COMMIT")
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._used -= freed
            self._watch()
        return count

    def pending(self, capture_id: str, stream: str | None = None) -> Iterator[tuple[str, int]]:
        """Unacknowledged (stream, index) of a capture, by stream then index."""
        sql = "SELECT stream, idx FROM units WHERE capture_id = ? AND payload IS NOT NULL"
        args: tuple[Any, ...] = (capture_id,)
        if stream is not None:
            sql += " AND stream = ?"
            args += (stream,)
        with self._lock:
            rows = self._db.execute(sql, args).fetchall()
        rows.sort(key=lambda r: (_stream_order(r[0]), r[1]))
        return iter([(str(s), int(i)) for s, i in rows])

    def pending_totals(self) -> tuple[int, int]:
        """Units and records not yet acknowledged, over every capture."""
        with self._lock:
            units = self._db.execute("SELECT COUNT(*) FROM units WHERE payload IS NOT NULL")
            n_units = int(units.fetchone()[0])
            records = self._db.execute("SELECT COUNT(*) FROM records WHERE payload IS NOT NULL")
            n_records = int(records.fetchone()[0])
        return n_units, n_records

    def next_index(self, capture_id: str, stream: str) -> int:
        """One more than the highest index the spool ever took of a capture's stream
        (acknowledged units included; 0 for none): where a restarted daemon continues."""
        with self._lock:
            row = self._db.execute(
                "SELECT MAX(idx) FROM units WHERE capture_id = ? AND stream = ?",
                (capture_id, stream),
            ).fetchone()
        return 0 if row is None or row[0] is None else int(row[0]) + 1

    def load(self, capture_id: str, stream: str, index: int) -> EncodedUnit:
        """The unacknowledged unit, decrypted and checked.

        Raises
        ------
        SpoolError
            No such unit, or it was acknowledged (its payload is gone).
        SpoolTampered
            Its payload or metadata was changed.
        """
        with self._lock:
            row = self._db.execute(
                "SELECT captured_at, key, sha256, size, payload FROM units"
                " WHERE capture_id = ? AND stream = ? AND idx = ?",
                (capture_id, stream, index),
            ).fetchone()
        where = f"{capture_id}/{stream}/{index}"
        if row is None:
            raise SpoolError(f"the spool holds no unit {where}")
        captured_at, key, digest, size, sealed = row
        if sealed is None:
            raise SpoolError(f"unit {where} was acknowledged: its payload is gone")
        data = self._open(
            bytes(sealed), _unit_aad(capture_id, stream, index, bool(key), captured_at), where
        )
        if hashlib.sha256(data).digest() != bytes(digest) or len(data) != size:
            raise SpoolTampered(f"unit {where} does not match its SHA-256: tampered with")
        return EncodedUnit(stream, index, data, bool(key), float(captured_at))

    # -- captures and visits

    def bind(self, capture_id: str, visit_id: str) -> None:
        """The server opened visit ``visit_id`` for this capture (idempotent).

        Raises
        ------
        SpoolError
            The capture is bound to another visit, or the visit to another capture.
        """
        if not visit_id:
            raise SpoolError("a visit id must not be empty")
        with self._lock:
            self._capture(capture_id)
            (bound,) = self._db.execute(
                "SELECT visit_id FROM captures WHERE capture_id = ?", (capture_id,)
            ).fetchone()
            if bound == visit_id:
                return
            if bound is not None:
                raise SpoolError(f"capture {capture_id} is bound to visit {bound}")
            try:
                self._db.execute(
                    "UPDATE captures SET visit_id = ? WHERE capture_id = ?", (visit_id, capture_id)
                )
            except sqlite3.IntegrityError:
                raise SpoolError(f"visit {visit_id} is bound to another capture") from None

    def visit_of(self, capture_id: str) -> str | None:
        """The visit a capture is bound to, if any."""
        with self._lock:
            row = self._db.execute(
                "SELECT visit_id FROM captures WHERE capture_id = ?", (capture_id,)
            ).fetchone()
        return None if row is None or row[0] is None else str(row[0])

    def capture_of(self, visit_id: str) -> str | None:
        """The capture bound to a visit, if any."""
        with self._lock:
            row = self._db.execute(
                "SELECT capture_id FROM captures WHERE visit_id = ?", (visit_id,)
            ).fetchone()
        return None if row is None else str(row[0])

    def captures(self) -> list[str]:
        """Every capture the spool knows, oldest first (e.g. to resume uploads)."""
        with self._lock:
            rows = self._db.execute(
                "SELECT capture_id FROM captures ORDER BY created_at, capture_id"
            ).fetchall()
        return [str(r[0]) for r in rows]

    # -- records

    def put_record(self, capture_id: str, kind: str, body: dict[str, Any]) -> int:
        """Keep a measurement (JSON ``body``) until acknowledged; returns its id.

        Raises
        ------
        SpoolFull
            No room under ``max_bytes``.
        """
        self._need_key()
        if not kind:
            raise SpoolError("a record kind must not be empty")
        plaintext = json.dumps(body, separators=(",", ":"), allow_nan=False).encode()
        with self._lock:
            self._grow(len(plaintext) + _NONCE + 16)
            try:
                self._db.execute("BEGIN IMMEDIATE")
                self._capture(capture_id)
                cur = self._db.execute(
                    "INSERT INTO records (capture_id, kind, created_at) VALUES (?, ?, ?)",
                    (capture_id, kind, time.time()),
                )
                record_id = int(cur.lastrowid or 0)
                sealed = self._seal(plaintext, _record_aad(capture_id, kind, record_id))
                self._db.execute("UPDATE records SET payload = ? WHERE id = ?", (sealed, record_id))
                self._db.execute("COMMIT")
            except BaseException:
                self._used -= len(plaintext) + _NONCE + 16
                if self._db.in_transaction:
                    self._db.execute("ROLLBACK")
                raise
        return record_id

    def pending_records(self, capture_id: str) -> Iterator[tuple[int, str, dict[str, Any]]]:
        """A capture's unacknowledged records as ``(id, kind, body)``, oldest first.

        Raises
        ------
        SpoolTampered
            A record's payload or metadata was changed.
        """
        self._need_key()
        with self._lock:
            rows = self._db.execute(
                "SELECT id, kind, payload FROM records WHERE capture_id = ?"
                " AND payload IS NOT NULL ORDER BY id",
                (capture_id,),
            ).fetchall()
        out = []
        for rid, kind, sealed in rows:
            aad = _record_aad(capture_id, kind, rid)
            body = json.loads(self._open(bytes(sealed), aad, f"record {rid}"))
            out.append((int(rid), str(kind), body))
        return iter(out)

    def acknowledge_record(self, record_id: int) -> bool:
        """The server holds this record: drop it. False when it was not pending."""
        with self._lock:
            row = self._db.execute(
                "SELECT LENGTH(payload) FROM records WHERE id = ? AND payload IS NOT NULL",
                (record_id,),
            ).fetchone()
            if row is None:
                return False
            self._db.execute(
                "UPDATE records SET payload = NULL, acked_at = ? WHERE id = ?",
                (time.time(), record_id),
            )
            self._used -= int(row[0])
            self._watch()
        return True

    # -- manifest

    def manifest(self, visit_id: str) -> dict[str, Any]:
        """What the robot captured and encoded for a visit, acknowledged or not::

            {"visit": ID, "streams": [{"stream": "camera-1", "frames": [{"index": N,
             "captured_at": ISO-8601 UTC, "key": bool, "sha256": HEX}, ...]}, ...]}

        Streams in camera order, frames by index.

        Raises
        ------
        SpoolError
            No capture is bound to ``visit_id``.
        """
        capture_id = self.capture_of(visit_id)
        if capture_id is None:
            raise SpoolError(f"no capture is bound to visit {visit_id}")
        with self._lock:
            rows = self._db.execute(
                "SELECT stream, idx, captured_at, key, sha256 FROM units WHERE capture_id = ?",
                (capture_id,),
            ).fetchall()
        streams: dict[str, list[tuple[int, float, int, bytes]]] = {}
        for stream, idx, at, key, digest in rows:
            streams.setdefault(str(stream), []).append((int(idx), float(at), key, bytes(digest)))
        return {
            "visit": visit_id,
            "streams": [
                {
                    "stream": name,
                    "frames": [
                        {"index": i, "captured_at": _iso(at), "key": bool(k), "sha256": d.hex()}
                        for i, at, k, d in sorted(streams[name])
                    ],
                }
                for name in sorted(streams, key=_stream_order)
            ],
        }
