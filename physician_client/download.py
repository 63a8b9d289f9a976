"""A visit copied to the physician's computer, encrypted at rest, and opened again offline.

``telemed physician download VISIT DIR`` writes (mode 0700 folder, 0600 files)::

    DIR/download.json            the header, plaintext: format, download id, visit id, the
                                 hospital's name, when, where the key is, a key check
    DIR/manifest.tdl             sealed: the server's manifest verbatim (per-unit SHA-256),
                                 where each unit lies, every file and its size, the header
    DIR/visit.tdl                sealed: the visit JSON (streams, distance, wound, sensors),
                                 the admin service's visit and patient, the comments
    DIR/media/STREAM/NNNNNN.tdl  sealed: consecutive units of one stream (at most
                                 CHUNK_UNITS units or about CHUNK_BYTES bytes)

Every ``.tdl`` file is ``MAGIC | nonce (12) | AES-256-GCM ciphertext + tag`` under the
download's key (``cryptography``'s AESGCM), with the associated data ``telemed-download/1 \\0
download id \\0 visit id \\0 path in DIR``: a file moved to another path, into another
download or another visit's download fails authentication. The key is 32 random bytes kept
in the OS keyring (service :data:`KEYRING_SERVICE`, the download id as the user) where a
usable keyring answers, else derived from a passphrase with scrypt (n = 2^17, r = 8, p = 1;
the salt and parameters in the header); the header's key check (the tag of an empty
plaintext) tells a wrong passphrase from damage. The manifest holds a copy of the header's
fields, so a changed header is found too. Nothing decrypted is written to disk: units are
sealed in memory and written sealed; :func:`open_download` reads them back into memory.

``telemed physician open DIR`` (:func:`open_download`) refuses the download unless every
file is there and nothing else is, every file authenticates, and every unit's SHA-256 is the
server manifest's; then :class:`OpenedDownload` serves units and decoded frames from memory
(files decrypted on demand, a few kept in a bounded cache) to the offline viewer
(:mod:`physician_client.viewer.offline`), decoding as the file server does
(:mod:`shared.codec.frames`).
"""

from __future__ import annotations

import asyncio
import base64
import bisect
import hashlib
import json
import os
import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from cryptography.exceptions import InvalidTag
from cryptography.hazmat.primitives.ciphers.aead import AESGCM
from cryptography.hazmat.primitives.kdf.scrypt import Scrypt
from numpy.typing import NDArray

from physician_client.client import ApiError, PhysicianClient
from physician_client.session import KeyringUnavailable, call_with_timeout
from shared.codec.composite import CompositeDecoder
from shared.codec.frames import FrameNotDecodable, check_run, decode_run
from shared.codec.lossless import CodecError
from shared.codec.lossy import MissingReference, Planes
from shared.errors import ConfigurationError, InputError, NotFoundError, TelemedError

FORMAT = "telemed-download"
VERSION = 1
HEADER_FILE = "download.json"
MANIFEST_FILE = "manifest.tdl"
RECORD_FILE = "visit.tdl"
MEDIA_DIR = "media"
#: The first bytes of every sealed file.
MAGIC = b"TMDL\x01"
NONCE_BYTES = 12
KEY_BYTES = 32
#: A media file is closed after this many units ...
CHUNK_UNITS = 256
#: ... or once it holds this many bytes.
CHUNK_BYTES = 4 << 20
#: The keyring service of download keys.
KEYRING_SERVICE = "telemed-download"
#: scrypt's parameters for a new download (OWASP's: 128 MiB, about half a second).
SCRYPT_N, SCRYPT_R, SCRYPT_P = 2**17, 8, 1
#: scrypt parameters accepted from a header (a bound on the work a damaged header asks).
SCRYPT_N_RANGE = (2**14, 2**20)
MIN_PASSPHRASE_CHARS = 8
#: Bound of the decrypted media files kept in memory, bytes.
CACHE_BYTES = 64 << 20
#: Most units decoded for one frame (as the file server's guard).
MAX_DECODE_UNITS = 4096
_AAD_LABEL = b"telemed-download/1"
_KEY_CHECK_PATH = "key-check"


class DownloadRefused(TelemedError):
    """The download cannot be opened: a wrong passphrase, or its key is not here."""

    status = 403
    title = "Download refused"
    slug = "download-refused"


class DownloadDamaged(TelemedError):
    """A file of the download is altered, damaged, missing or extra (named in the message)."""

    exit_code = 3
    status = 409
    title = "Download damaged"
    slug = "download-damaged"


# --- keys --------------------------------------------------------------------------------


@dataclass
class KeySource:
    """Where a download's key comes from.

    Attributes
    ----------
    keyring : Any or None
        A usable keyring backend (``keyring``'s interface), or ``None`` where there is none.
    passphrase : callable
        ``passphrase(new)`` returns the passphrase (``new``: for a new download, asked
        twice at a prompt); raises :class:`~shared.errors.TelemedError` when none can be had.
    timeout_s : float
        Longest wait for a keyring call.
    """

    keyring: Any
    passphrase: Callable[[bool], str]
    timeout_s: float = 3.0

    def _call(self, action: Callable[[Any], Any]) -> Any:
        backend = self.keyring
        return call_with_timeout(lambda: action(backend), self.timeout_s)

    def store(self, name: str, key: bytes) -> bool:
        """Keep ``key`` in the keyring; whether it is there now (read back)."""
        if self.keyring is None:
            return False
        try:
            self._call(lambda kr: kr.set_password(KEYRING_SERVICE, name, key.hex()))
            return bool(self._call(lambda kr: kr.get_password(KEYRING_SERVICE, name)) == key.hex())
        except KeyringUnavailable:
            return False

    def load(self, name: str) -> bytes | None:
        """The key kept under ``name``, or ``None`` (no keyring, no entry, or unreadable)."""
        if self.keyring is None:
            return None
        try:
            text = self._call(lambda kr: kr.get_password(KEYRING_SERVICE, name))
        except KeyringUnavailable:
            return None
        try:
            key = bytes.fromhex(str(text)) if text else b""
        except ValueError:
            return None
        return key if len(key) == KEY_BYTES else None

    def forget(self, name: str) -> None:
        """Remove the key kept under ``name`` (if any)."""
        if self.keyring is None:
            return
        try:
            self._call(lambda kr: kr.delete_password(KEYRING_SERVICE, name))
        except KeyringUnavailable:
            pass  # nothing there, or unreachable: nothing more to do


def _b64(data: bytes) -> str:
    return base64.b64encode(data).decode("ascii")


def _unb64(text: Any, what: str) -> bytes:
    try:
        return base64.b64decode(str(text), validate=True)
    except ValueError as exc:
        raise DownloadDamaged(f"{HEADER_FILE} is damaged ({what})") from exc


def _scrypt(passphrase: str, salt: bytes, n: int, r: int, p: int) -> bytes:
    return Scrypt(salt=salt, length=KEY_BYTES, n=n, r=r, p=p).derive(passphrase.encode("utf-8"))


def _aad(download_id: str, visit_id: str, path: str) -> bytes:
    return b"\0".join((_AAD_LABEL, download_id.encode(), visit_id.encode(), path.encode()))


def seal(key: bytes, download_id: str, visit_id: str, path: str, plaintext: bytes) -> bytes:
    """One sealed file: ``MAGIC | nonce | AES-256-GCM(plaintext)``, bound to ``path``."""
    nonce = os.urandom(NONCE_BYTES)
    aad = _aad(download_id, visit_id, path)
    return MAGIC + nonce + AESGCM(key).encrypt(nonce, plaintext, aad)


def unseal(key: bytes, download_id: str, visit_id: str, path: str, data: bytes) -> bytes:
    """The plaintext of a sealed file.

    Raises
    ------
    DownloadDamaged
        Not a sealed file, or it fails authentication (altered, damaged, moved).
    """
    head = len(MAGIC) + NONCE_BYTES
    if len(data) < head + 16 or not data.startswith(MAGIC):
        raise DownloadDamaged(f"{path} is damaged: not a sealed download file")
    nonce = data[len(MAGIC) : head]
    try:
        return AESGCM(key).decrypt(nonce, data[head:], _aad(download_id, visit_id, path))
    except InvalidTag as exc:
        raise DownloadDamaged(f"{path} failed authentication: it was altered or damaged") from exc


# --- writing -----------------------------------------------------------------------------


def _iso_now() -> str:
    return datetime.now(UTC).isoformat().replace("+00:00", "Z")


def _write_new(path: Path, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view) :]
        os.fsync(fd)
    finally:
        os.close(fd)


@dataclass
class _Writer:
    """Sealed files going into ``root`` (removed again by :meth:`discard`)."""

    root: Path
    key: bytes
    download_id: str
    visit_id: str
    files: dict[str, dict[str, int]] = field(default_factory=dict)
    written: list[Path] = field(default_factory=list)
    dirs: list[Path] = field(default_factory=list)

    def put(self, rel: str, plaintext: bytes, units: int | None = None) -> None:
        path = self.root / rel
        if not path.parent.exists():
            missing = [p for p in reversed(path.parents) if not p.exists()]
            for d in missing:
                d.mkdir(mode=0o700)
                self.dirs.append(d)
        data = seal(self.key, self.download_id, self.visit_id, rel, plaintext)
        _write_new(path, data)
        self.written.append(path)
        entry = {"size": len(data)}
        if units is not None:
            entry["units"] = units
        self.files[rel] = entry

    def discard(self) -> None:
        for path in reversed(self.written):
            path.unlink(missing_ok=True)
        for d in reversed(self.dirs):
            try:
                d.rmdir()
            except OSError:
                pass


def _prepare(target: Path) -> bool:
    """Make sure ``target`` is an empty folder; whether it was made here."""
    if target.exists():
        if not target.is_dir():
            raise InputError(f"{target} exists and is not a folder")
        if any(target.iterdir()):
            raise InputError(f"{target} is not empty: give a new or empty folder")
        return False
    try:
        target.mkdir(mode=0o700, parents=True)
    except OSError as exc:
        raise InputError(f"cannot make {target}: {exc.strerror or exc}") from exc
    return True


def _passphrase(keys: KeySource, new: bool) -> str:
    text = keys.passphrase(new)
    if new and len(text) < MIN_PASSPHRASE_CHARS:
        raise InputError(f"the passphrase must have at least {MIN_PASSPHRASE_CHARS} characters")
    if not text:
        raise InputError("no passphrase given")
    return text


def _new_key(
    keys: KeySource, download_id: str, use_passphrase: bool
) -> tuple[bytes, dict[str, Any]]:
    """The new download's key and the header's ``key`` entry."""
    if not use_passphrase and keys.keyring is not None:
        key = os.urandom(KEY_BYTES)
        if keys.store(download_id, key):
            return key, {"source": "keyring", "service": KEYRING_SERVICE, "name": download_id}
    text = _passphrase(keys, new=True)
    salt = os.urandom(16)
    key = _scrypt(text, salt, SCRYPT_N, SCRYPT_R, SCRYPT_P)
    return key, {"source": "passphrase", "kdf": "scrypt", "n": SCRYPT_N, "r": SCRYPT_R,
                 "p": SCRYPT_P, "salt": _b64(salt)}  # fmt: skip


def _key_check(key: bytes, download_id: str, visit_id: str) -> str:
    nonce = os.urandom(NONCE_BYTES)
    aad = _aad(download_id, visit_id, _KEY_CHECK_PATH)
    return _b64(nonce + AESGCM(key).encrypt(nonce, b"", aad))


def _frames_by_stream(manifest: dict[str, Any]) -> dict[str, list[dict[str, Any]]]:
    out: dict[str, list[dict[str, Any]]] = {}
    for s in manifest.get("streams") or []:
        frames = sorted(s.get("frames") or [], key=lambda f: int(f["index"]))
        out[str(s["stream"])] = frames
    return out


async def _optional(action: Callable[[], Any]) -> Any:
    try:
        return await action()
    except ApiError:
        return None


async def download_visit(
    client: PhysicianClient,
    visit_id: str,
    target: Path,
    keys: KeySource,
    *,
    use_passphrase: bool = False,
) -> dict[str, Any]:
    """Copy one visit into ``target``, sealed (see the module's docstring).

    Parameters
    ----------
    client : PhysicianClient
        The signed-in client of the visit's hospital.
    visit_id : str
        The visit (encounter id).
    target : Path
        A new or empty folder.
    keys : KeySource
        The keyring (if any) and how to ask for a passphrase.
    use_passphrase : bool, optional
        Protect with a passphrase even where a keyring answers (to open it elsewhere).

    Returns
    -------
    dict
        What was written: ``{"visit", "directory", "download_id", "hospital", "key",
        "files", "bytes", "units": {stream: count}}``.

    Raises
    ------
    ApiError
        The hospital refused (a visit the physician may not see: 404).
    TelemedError
        No passphrase, a unit that does not match the manifest, a folder in the way.
    """
    view = await client.visit(visit_id)  # refused here when the visit is not ours to see
    made = _prepare(target)
    download_id = str(uuid.uuid4())
    writer: _Writer | None = None
    key_entry: dict[str, Any] = {}
    try:
        manifest = await client.manifest(visit_id)
        comments = await client.comments(visit_id)
        patient_id = (view.get("visit") or {}).get("patient_id")
        patient = await _optional(
            lambda: _json(client.request("GET", f"/patients/{patient_id}", service="admin"))
        ) if patient_id else None  # fmt: skip
        summary = await _optional(
            lambda: _json(client.request("GET", f"/visits/{visit_id}", service="admin"))
        )
        key, key_entry = _new_key(keys, download_id, use_passphrase)
        writer = _Writer(target, key, download_id, visit_id)
        layout: dict[str, list[list[Any]]] = {}
        counts: dict[str, int] = {}
        for stream, frames in _frames_by_stream(manifest).items():
            layout[stream] = await _copy_stream(client, writer, visit_id, stream, frames)
            counts[stream] = len(frames)
        header = {
            "format": FORMAT,
            "version": VERSION,
            "download_id": download_id,
            "visit": visit_id,
            "hospital": client.session.hospital,
            "server_url": client.session.server_url,
            "created_at": _iso_now(),
            "key": key_entry,
        }
        record = {"visit": view, "admin_visit": summary, "patient": patient,
                  "comments": comments}  # fmt: skip
        writer.put(RECORD_FILE, json.dumps(record).encode())
        sealed_manifest = {
            "format": FORMAT,
            "version": VERSION,
            "header": header,
            "server_manifest": manifest,
            "layout": layout,
            "files": dict(writer.files),
        }
        writer.put(MANIFEST_FILE, json.dumps(sealed_manifest).encode())
        body = json.dumps({**header, "key_check": _key_check(key, download_id, visit_id)},
                          indent=2).encode()  # fmt: skip
        _write_new(target / HEADER_FILE, body)
        writer.written.append(target / HEADER_FILE)
    except BaseException:
        _undo(writer, keys, key_entry, download_id, target if made else None)
        raise
    return {
        "visit": visit_id,
        "directory": str(target),
        "download_id": download_id,
        "hospital": client.session.hospital,
        "key": key_entry["source"],
        "files": len(writer.files) + 1,
        "bytes": sum(f["size"] for f in writer.files.values()) + len(body),
        "units": counts,
    }


def _undo(writer: _Writer | None, keys: KeySource, key_entry: dict[str, Any], download_id: str,
          made: Path | None) -> None:  # fmt: skip
    """Remove what a failed download wrote (files, folders, its keyring entry)."""
    if writer is not None:
        writer.discard()
    if key_entry.get("source") == "keyring":
        keys.forget(download_id)
    if made is not None:
        try:
            made.rmdir()
        except OSError:
            pass


async def _json(response: Any) -> Any:
    return (await response).json()


async def _copy_stream(
    client: PhysicianClient,
    writer: _Writer,
    visit_id: str,
    stream: str,
    frames: list[dict[str, Any]],
) -> list[list[Any]]:
    """Fetch one stream's units, check each against the manifest, seal them in files; the
    layout rows ``[index, file, offset, size]``."""
    if not frames:
        return []
    want = {int(f["index"]): str(f["sha256"]) for f in frames}
    rows: list[list[Any]] = []
    chunk: list[bytes] = []
    pending: list[tuple[int, int]] = []  # (index, size) of the chunk's units
    size = 0
    seq = 0

    async def flush() -> None:
        nonlocal chunk, pending, size, seq
        if not chunk:
            return
        rel = f"{MEDIA_DIR}/{stream}/{seq:06d}.tdl"
        await asyncio.to_thread(writer.put, rel, b"".join(chunk), len(chunk))
        offset = 0
        for index, n in pending:
            rows.append([index, rel, offset, n])
            offset += n
        chunk, pending, size, seq = [], [], 0, seq + 1

    got: set[int] = set()
    units = client.stream_units(visit_id, stream, first=min(want), last=max(want),
                                download=writer.download_id)  # fmt: skip
    async for index, unit, _key, _captured in units:
        expected = want.get(index)
        if expected is None or index in got:
            continue  # stored after the manifest was read (a visit in progress), or repeated
        if hashlib.sha256(unit).hexdigest() != expected:
            raise DownloadDamaged(
                f"the server sent unit {index} of {stream} unlike its manifest (SHA-256)"
            )
        got.add(index)
        chunk.append(unit)
        pending.append((index, len(unit)))
        size += len(unit)
        if len(chunk) >= CHUNK_UNITS or size >= CHUNK_BYTES:
            await flush()
    await flush()
    if len(got) != len(want):
        first = min(set(want) - got)
        raise DownloadDamaged(
            f"the server did not send every unit of {stream} ({len(got)} of {len(want)}; "
            f"unit {first} is missing)"
        )
    return rows


# --- opening -----------------------------------------------------------------------------


def _read_header(root: Path) -> dict[str, Any]:
    path = root / HEADER_FILE
    if not root.is_dir():
        raise InputError(f"{root} is not a folder")
    try:
        header = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise InputError(
            f"{root} holds no telemed download ({HEADER_FILE} is missing; "
            "an unfinished download leaves none)"
        ) from exc
    except (OSError, ValueError) as exc:
        raise DownloadDamaged(f"{HEADER_FILE} is damaged: {exc}") from exc
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise DownloadDamaged(f"{HEADER_FILE} is not a telemed download's header")
    if header.get("version") != VERSION:
        raise ConfigurationError(
            f"this download is format version {header.get('version')!r}; this client reads "
            f"version {VERSION}"
        )
    try:
        uuid.UUID(str(header["download_id"]))
        uuid.UUID(str(header["visit"]))
    except (KeyError, ValueError) as exc:
        raise DownloadDamaged(f"{HEADER_FILE} is damaged (ids)") from exc
    return header


def _open_key(root: Path, header: dict[str, Any], keys: KeySource) -> bytes:
    entry = header.get("key")
    if not isinstance(entry, dict):
        raise DownloadDamaged(f"{HEADER_FILE} is damaged (key)")
    download_id, visit_id = str(header["download_id"]), str(header["visit"])
    source = entry.get("source")
    if source == "keyring":
        key = keys.load(download_id)
        if key is None:
            raise DownloadRefused(
                f"the key of the download in {root} is not in this computer's keyring (it "
                "opens where it was downloaded; download with --use-passphrase to move one)"
            )
        wrong = f"the keyring's key does not open the download in {root}"
    elif source == "passphrase" and entry.get("kdf") == "scrypt":
        try:
            n, r, p = int(entry["n"]), int(entry["r"]), int(entry["p"])
        except (KeyError, TypeError, ValueError) as exc:
            raise DownloadDamaged(f"{HEADER_FILE} is damaged (scrypt parameters)") from exc
        low, high = SCRYPT_N_RANGE
        if not (low <= n <= high and n & (n - 1) == 0 and 1 <= r <= 32 and 1 <= p <= 16):
            raise DownloadDamaged(f"{HEADER_FILE} is damaged (scrypt parameters out of range)")
        salt = _unb64(entry.get("salt"), "salt")
        key = _scrypt(_passphrase(keys, new=False), salt, n, r, p)
        wrong = f"wrong passphrase: it does not open the download in {root}"
    else:
        raise DownloadDamaged(f"{HEADER_FILE} names no key this client knows")
    check = _unb64(header.get("key_check"), "key check")
    try:
        nonce = check[:NONCE_BYTES]
        AESGCM(key).decrypt(nonce, check[NONCE_BYTES:], _aad(download_id, visit_id,
                                                              _KEY_CHECK_PATH))  # fmt: skip
    except (InvalidTag, ValueError) as exc:
        raise DownloadRefused(wrong) from exc
    return key


def _present(root: Path) -> set[str]:
    """Every entry under ``root`` as a relative path (folders apart: they must hold files)."""
    out: set[str] = set()
    for dirpath, dirnames, filenames in os.walk(root):
        base = Path(dirpath)
        for name in filenames:
            out.add((base / name).relative_to(root).as_posix())
        for name in dirnames:
            p = base / name
            if p.is_symlink() or not any(p.iterdir()):
                out.add(p.relative_to(root).as_posix() + ("" if p.is_symlink() else "/"))
    return out


@dataclass(frozen=True)
class _Unit:
    index: int
    file: str
    offset: int
    size: int
    sha256: str
    key: bool
    captured_at: str


class OpenedDownload:
    """A verified download, its records in memory and its media read on demand.

    Built by :func:`open_download` only.
    """

    def __init__(self, root: Path, header: dict[str, Any], key: bytes,
                 manifest: dict[str, Any], record: dict[str, Any]) -> None:  # fmt: skip
        self.root = root
        self.header = header
        self._key = key
        self.sealed_manifest = manifest
        self.record = record
        self.download_id = str(header["download_id"])
        self.visit_id = str(header["visit"])
        self.hospital = str(header.get("hospital") or "offline")
        self.units: dict[str, list[_Unit]] = {}
        self._indices: dict[str, list[int]] = {}
        self._files: OrderedDict[str, bytes] = OrderedDict()
        self._cached = 0
        self._lock = threading.Lock()
        self._decoders: dict[str, tuple[CompositeDecoder, int]] = {}
        self._frames: OrderedDict[tuple[str, int], tuple[Planes, NDArray[np.bool_]]] = OrderedDict()
        self._stream_locks: dict[str, threading.Lock] = {}

    @property
    def server_manifest(self) -> dict[str, Any]:
        """The file server's manifest, as it was at the download."""
        found: dict[str, Any] = self.sealed_manifest["server_manifest"]
        return found

    def info(self) -> dict[str, Any]:
        """What the page and ``open`` say of the download (no patient data)."""
        return {
            "visit": self.visit_id,
            "download_id": self.download_id,
            "hospital": self.hospital,
            "downloaded_at": self.header.get("created_at"),
            "key": (self.header.get("key") or {}).get("source"),
            "files": len(self.sealed_manifest.get("files") or {}) + 2,  # + manifest, header
            "units": {s: len(u) for s, u in self.units.items()},
        }

    def add_stream(self, stream: str, units: list[_Unit]) -> None:
        """The units of ``stream``, in index order (:func:`open_download` only)."""
        self.units[stream] = units
        self._indices[stream] = [u.index for u in units]

    # --- files and units ---------------------------------------------------------------

    def read(self, rel: str) -> bytes:
        """The plaintext of one sealed file (authenticated on every read from disk)."""
        with self._lock:
            found = self._files.get(rel)
            if found is not None:
                self._files.move_to_end(rel)
                return found
        try:
            data = (self.root / rel).read_bytes()
        except OSError as exc:
            raise DownloadDamaged(f"{rel} cannot be read: {exc.strerror or exc}") from exc
        plaintext = unseal(self._key, self.download_id, self.visit_id, rel, data)
        with self._lock:
            self._files[rel] = plaintext
            self._cached += len(plaintext)
            while self._cached > CACHE_BYTES and len(self._files) > 1:
                _, gone = self._files.popitem(last=False)
                self._cached -= len(gone)
        return plaintext

    def unit_bytes(self, unit: _Unit) -> bytes:
        """One unit's bytes, checked against the manifest's SHA-256."""
        data = self.read(unit.file)[unit.offset : unit.offset + unit.size]
        if len(data) != unit.size or hashlib.sha256(data).hexdigest() != unit.sha256:
            raise DownloadDamaged(f"{unit.file}: a unit does not match the manifest's SHA-256")
        return data

    def position(self, stream: str, index: int) -> int:
        """Where unit ``index`` is in ``stream``'s list.

        Raises
        ------
        NotFoundError
            The download holds no such unit.
        """
        indices = self._indices.get(stream) or []
        pos = bisect.bisect_left(indices, index)
        if pos >= len(indices) or indices[pos] != index:
            raise NotFoundError(f"the download holds no frame {index} of {stream}")
        return pos

    def unit(self, stream: str, index: int) -> bytes:
        """The raw unit ``index`` of ``stream``."""
        return self.unit_bytes(self.units[stream][self.position(stream, index)])

    # --- frames ------------------------------------------------------------------------

    def frame(self, stream: str, index: int) -> tuple[Planes, NDArray[np.bool_], str]:
        """Decode frame ``index`` of a camera stream from the latest key unit at or before it
        (as the file server does): the planes, the exact-ROI mask, the capture time.

        Raises
        ------
        NotFoundError
            No such frame.
        FrameNotDecodable
            No key unit before it, or a unit it needs is missing or not a picture.
        """
        pos = self.position(stream, index)
        units = self.units[stream]
        captured = units[pos].captured_at
        lock = self._stream_locks.setdefault(stream, threading.Lock())
        with lock:
            held = self._frames.get((stream, index))
            if held is not None:
                self._frames.move_to_end((stream, index))
                return held[0], held[1], captured
            key_pos = next((p for p in range(pos, -1, -1) if units[p].key), None)
            if key_pos is None:
                raise FrameNotDecodable(f"no key unit of {stream} at or before frame {index}")
            if pos - key_pos >= MAX_DECODE_UNITS:
                raise FrameNotDecodable(
                    f"frame {index} is more than {MAX_DECODE_UNITS} units past a key"
                )
            planes, mask = self._decode(stream, key_pos, pos)
            h, w = planes[0].shape
            full = mask if mask is not None else np.zeros((h, w), np.bool_)
            kept = ([np.array(p, copy=True) for p in planes], np.array(full, copy=True))
            self._frames[(stream, index)] = kept
            while len(self._frames) > 8:
                self._frames.popitem(last=False)
            return kept[0], kept[1], captured

    def _decode(self, stream: str, key_pos: int, pos: int) -> tuple[Planes, Any]:
        units = self.units[stream]
        held = self._decoders.pop(stream, None)
        start, decoder = key_pos, None
        if held is not None and key_pos <= held[1] < pos:
            decoder, start = held[0], held[1] + 1  # go on from the last frame decoded
        data = [self.unit_bytes(u) for u in units[start : pos + 1]]
        if decoder is not None:
            check_run([self.unit_bytes(units[start - 1]), *data])
        else:
            decoder = CompositeDecoder()
        try:
            planes, mask = decode_run(data, decoder)
        except MissingReference as exc:
            raise FrameNotDecodable(
                f"frame {units[pos].index} of {stream} cannot be decoded: {exc}"
            ) from exc
        except CodecError as exc:
            raise FrameNotDecodable(
                f"frame {units[pos].index} of {stream} is not a picture: {exc}"
            ) from exc
        self._decoders[stream] = (decoder, pos)
        return planes, mask


def _verify(root: Path, header: dict[str, Any], key: bytes) -> OpenedDownload:
    download_id, visit_id = str(header["download_id"]), str(header["visit"])
    try:
        manifest = json.loads(unseal(key, download_id, visit_id, MANIFEST_FILE,
                                     _bytes(root, MANIFEST_FILE)))  # fmt: skip
    except ValueError as exc:
        raise DownloadDamaged(f"{MANIFEST_FILE} is damaged: {exc}") from exc
    if not isinstance(manifest, dict) or not isinstance(manifest.get("files"), dict):
        raise DownloadDamaged(f"{MANIFEST_FILE} is not a download's manifest")
    copy = {k: v for k, v in header.items() if k != "key_check"}
    if manifest.get("header") != copy:
        raise DownloadDamaged(f"{HEADER_FILE} was altered: it differs from the sealed manifest")
    files: dict[str, Any] = manifest["files"]
    expected = {HEADER_FILE, MANIFEST_FILE, *files}
    present = _present(root)
    missing, extra = sorted(expected - present), sorted(present - expected)
    if missing:
        raise DownloadDamaged(f"{missing[0]} is missing from the download in {root}")
    if extra:
        raise DownloadDamaged(f"{extra[0]} does not belong to the download in {root}")
    record = json.loads(_checked(root, key, download_id, visit_id, RECORD_FILE, files))
    opened = OpenedDownload(root, header, key, manifest, record)
    layout = manifest.get("layout") or {}
    by_stream = _frames_by_stream(manifest.get("server_manifest") or {})
    if set(layout) != set(by_stream):
        raise DownloadDamaged(f"{MANIFEST_FILE} is damaged: streams differ from the server's")
    placed: dict[str, list[_Unit]] = {}  # file -> its units, in order
    for stream, frames in by_stream.items():
        rows = layout[stream]
        if [int(r[0]) for r in rows] != [int(f["index"]) for f in frames]:
            raise DownloadDamaged(f"{MANIFEST_FILE} is damaged: {stream}'s units differ")
        units = []
        for row, f in zip(rows, frames, strict=True):
            unit = _Unit(int(row[0]), str(row[1]), int(row[2]), int(row[3]), str(f["sha256"]),
                         bool(f.get("key")), str(f.get("captured_at") or ""))  # fmt: skip
            if unit.file not in files:
                raise DownloadDamaged(f"{MANIFEST_FILE} is damaged: {unit.file} is not listed")
            placed.setdefault(unit.file, []).append(unit)
            units.append(unit)
        opened.add_stream(stream, units)
    for rel in sorted(files):
        if rel == RECORD_FILE:
            continue
        plaintext = _checked(root, key, download_id, visit_id, rel, files)
        end = 0
        for u in placed.get(rel, []):
            piece = plaintext[u.offset : u.offset + u.size]
            if u.offset != end or hashlib.sha256(piece).hexdigest() != u.sha256:
                raise DownloadDamaged(
                    f"{rel}: unit {u.index} does not match the manifest's SHA-256"
                )
            end = u.offset + u.size
        if end != len(plaintext):
            raise DownloadDamaged(f"{rel} holds bytes the manifest does not account for")
    return opened


def _bytes(root: Path, rel: str) -> bytes:
    try:
        return (root / rel).read_bytes()
    except FileNotFoundError as exc:
        raise DownloadDamaged(f"{rel} is missing from the download in {root}") from exc
    except OSError as exc:
        raise DownloadDamaged(f"{rel} cannot be read: {exc.strerror or exc}") from exc


def _checked(root: Path, key: bytes, download_id: str, visit_id: str, rel: str,
             files: dict[str, Any]) -> bytes:  # fmt: skip
    data = _bytes(root, rel)
    listed = files.get(rel) or {}
    if listed.get("size") != len(data):
        raise DownloadDamaged(f"{rel} is not the size the manifest records: it was altered")
    return unseal(key, download_id, visit_id, rel, data)


def open_download(root: Path, keys: KeySource) -> OpenedDownload:
    """Open and verify the download in ``root``.

    Every file must be there and nothing else, every file must authenticate under the
    download's key, every unit's SHA-256 must be the server manifest's.

    Raises
    ------
    InputError
        ``root`` holds no download.
    DownloadRefused
        A wrong passphrase, or the keyring holds no key for it.
    DownloadDamaged
        A file is altered, damaged, missing or extra (named in the message); exit status 3.
    """
    header = _read_header(root)
    key = _open_key(root, header, keys)
    return _verify(root, header, key)
