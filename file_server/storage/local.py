"""The blob store on a local volume (the hospital's RAID array mounted as a directory).

Layout: ``root/objects/<key>``; directories 0700, files 0600. ``put`` writes a temporary file
``<name>~<random>.tmp`` in the object's directory (``~`` is outside the key alphabet, so no key
names a temporary), fsyncs it, renames it over the object and fsyncs the directory: a reader
sees the old object or the whole new one, and once ``put`` returns the object is on disk.
Blocking I/O runs in worker threads (``asyncio.to_thread``). At open, temporaries a crash
left behind are removed: those untouched for :data:`SWEEP_AGE_S`, never a younger one, which
may be another process's put in flight (``telemed server backup`` or ``manifest`` open the
volume beside the running server).
"""

from __future__ import annotations

import asyncio
import builtins
import errno
import os
import secrets
import time
from collections.abc import AsyncIterator
from pathlib import Path

from file_server.storage.base import (
    BlobMissing,
    StorageError,
    StorageFull,
    check_key,
    check_prefix,
    check_range,
    is_listed,
    quarantine_key,
)

DIR_MODE = 0o700
FILE_MODE = 0o600
_TMP_MARK = "~"
_TMP_SUFFIX = ".tmp"
_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT})
#: A temporary untouched this long (seconds) is a crash's leftover; a put takes far less.
SWEEP_AGE_S = 3600.0


def _write_all(fd: int, data: bytes) -> None:
    """Write all of ``data`` to ``fd`` (``os.write`` may write less than asked)."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _is_temporary(name: str) -> bool:
    return _TMP_MARK in name and name.endswith(_TMP_SUFFIX)


class LocalVolume:
    """A :class:`~file_server.storage.base.BlobStore` on a directory.

    Parameters
    ----------
    root : Path
        The volume's directory (default in the file server: ``WORKDIR/storage``); created
        (0700) if missing.
    reserve_bytes : int
        Free-space floor in bytes: ``put`` raises :class:`StorageFull` rather than leave
        less than this free (room for the database, logs and the operator). 0 disables it.
        Checked before each write, so concurrent puts may each pass it: a floor, not a quota.

    Notes
    -----
    Construction creates the directories and sweeps temporaries synchronously (blocking
    I/O, once, at startup).
    """

    def __init__(self, root: Path, *, reserve_bytes: int = 0) -> None:
        if reserve_bytes < 0:
            raise ValueError("reserve_bytes must be >= 0")
        self.root = Path(root)
        self.objects = self.root / "objects"
        self.reserve_bytes = reserve_bytes
        self._mkdirs(self.objects)
        self.sweep_temporaries()

    def __repr__(self) -> str:
        return f"LocalVolume({str(self.root)!r})"

    # -- helpers (run in worker threads) -------------------------------------------------

    def _path(self, key: str) -> Path:
        return self.objects / key

    def _mkdirs(self, directory: Path) -> None:
        """Create ``directory`` and missing parents (0700), fsyncing each new entry."""
        missing: builtins.list[Path] = []
        while not directory.is_dir():
            missing.append(directory)
            directory = directory.parent
        for path in reversed(missing):
            try:
                path.mkdir(mode=DIR_MODE)
            except FileExistsError:
                if not path.is_dir():
                    raise
            else:
                _fsync_dir(path.parent)

    def _put_sync(self, key: str, data: bytes) -> None:
        path = self._path(key)
        if self.reserve_bytes:
            free = self._free_sync()
            if free - len(data) < self.reserve_bytes:
                raise StorageFull(
                    f"put {key!r} refused: {len(data)} bytes would leave {free - len(data)} "
                    f"bytes free, below the {self.reserve_bytes}-byte reserve"
                )
        tmp: Path | None = None
        try:
            self._mkdirs(path.parent)
            tmp = path.with_name(f"{path.name}{_TMP_MARK}{secrets.token_hex(8)}{_TMP_SUFFIX}")
            fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, FILE_MODE)
            try:
                _write_all(fd, data)
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, path)
            tmp = None
            _fsync_dir(path.parent)
        except OSError as exc:
            if tmp is not None:
                tmp.unlink(missing_ok=True)
            if exc.errno in _FULL_ERRNOS:
                raise StorageFull(f"put {key!r}: volume full ({exc.strerror})") from exc
            if isinstance(exc, NotADirectoryError | IsADirectoryError | FileExistsError):
                raise StorageError(
                    f"put {key!r}: key collides with a directory or object of another key"
                ) from exc
            raise StorageError(f"put {key!r} failed: {exc.strerror or exc}") from exc
        except BaseException:
            if tmp is not None:
                tmp.unlink(missing_ok=True)
            raise

    def _read_sync(self, key: str, start: int = 0, end: int | None = None) -> bytes:
        try:
            with open(self._path(key), "rb") as f:
                if end is None:
                    return f.read()
                size = os.fstat(f.fileno()).st_size
                if start >= size:
                    return b""
                f.seek(start)
                return f.read(min(end, size) - start)  # never ask for more than is there
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError) as exc:
            raise BlobMissing(key) from exc
        except OSError as exc:
            raise StorageError(f"read {key!r} failed: {exc.strerror or exc}") from exc

    def _delete_sync(self, key: str) -> None:
        path = self._path(key)
        try:
            path.unlink()
        except (FileNotFoundError, NotADirectoryError, IsADirectoryError):
            return  # nothing stored under this key
        except OSError as exc:
            raise StorageError(f"delete {key!r} failed: {exc.strerror or exc}") from exc
        _fsync_dir(path.parent)

    def _quarantine_sync(self, key: str, new_key: str) -> None:
        src, dst = self._path(key), self._path(new_key)
        if not src.is_file():
            raise BlobMissing(key)
        try:
            self._mkdirs(dst.parent)
            os.replace(src, dst)
            _fsync_dir(dst.parent)
            _fsync_dir(src.parent)
        except FileNotFoundError as exc:
            raise BlobMissing(key) from exc
        except OSError as exc:
            raise StorageError(f"quarantine {key!r} failed: {exc.strerror or exc}") from exc

    def _list_sync(self, prefix: str) -> builtins.list[tuple[str, int]]:
        # Walk only the deepest directory the prefix names fully.
        head = prefix.rpartition("/")[0]
        top = self.objects / head if head else self.objects
        found: builtins.list[tuple[str, int]] = []
        for dirpath, _dirs, files in os.walk(top):
            rel = Path(dirpath).relative_to(self.objects).as_posix()
            for name in files:
                if _is_temporary(name):
                    continue
                key = name if rel == "." else f"{rel}/{name}"
                if is_listed(key, prefix):
                    try:
                        size = os.stat(os.path.join(dirpath, name)).st_size
                    except FileNotFoundError:
                        continue  # deleted while we walked
                    found.append((key, size))
        found.sort()
        return found

    def _free_sync(self) -> int:
        st = os.statvfs(self.objects)
        return st.f_bavail * st.f_frsize

    # -- public --------------------------------------------------------------------------

    def sweep_temporaries(self, min_age_s: float = SWEEP_AGE_S) -> int:
        """Remove the temporary files a crash left behind, those last modified over
        ``min_age_s`` seconds ago; return how many (blocking).

        Called at open. A younger temporary may be a put in flight in another process that
        has the volume open (the server, while a CLI command opens it too): it is kept.
        """
        removed = 0
        cutoff = time.time() - min_age_s
        for dirpath, _dirs, files in os.walk(self.objects):
            for name in files:
                if not _is_temporary(name):
                    continue
                path = Path(dirpath, name)
                try:
                    if path.stat().st_mtime > cutoff:
                        continue
                    path.unlink()
                except FileNotFoundError:
                    continue  # renamed over its object meanwhile
                removed += 1
        return removed

    async def put(self, key: str, data: bytes) -> None:
        """Store ``data`` atomically and durably (see the module docstring)."""
        check_key(key, writable=True)
        await asyncio.to_thread(self._put_sync, key, bytes(data))

    async def get(self, key: str) -> bytes:
        """The whole object; :class:`BlobMissing` if absent."""
        check_key(key)
        return await asyncio.to_thread(self._read_sync, key)

    async def get_range(self, key: str, start: int, end: int) -> bytes:
        """Bytes ``[start, end)`` of the object (shorter past its end)."""
        check_key(key)
        check_range(start, end)
        return await asyncio.to_thread(self._read_sync, key, start, end)

    async def delete(self, key: str) -> None:
        """Remove the object (idempotent)."""
        check_key(key)
        await asyncio.to_thread(self._delete_sync, key)

    async def exists(self, key: str) -> bool:
        """Whether the object exists."""
        check_key(key)
        return await asyncio.to_thread(self._path(key).is_file)

    async def quarantine(self, key: str) -> str:
        """Rename the object to ``quarantine/<key>`` (atomic); return the new key."""
        new_key = quarantine_key(key)
        await asyncio.to_thread(self._quarantine_sync, key, new_key)
        return new_key

    async def free_bytes(self) -> int | None:
        """Bytes available to unprivileged writers on the volume (``statvfs``)."""
        return await asyncio.to_thread(self._free_sync)

    async def aclose(self) -> None:
        """Nothing to release (files are closed after each call)."""

    async def list(self, prefix: str = "") -> AsyncIterator[tuple[str, int]]:
        """``(key, size in bytes)`` of the objects under ``prefix``, sorted by key."""
        check_prefix(prefix)
        for item in await asyncio.to_thread(self._list_sync, prefix):
            yield item
