"""The blob store interface shared by the local volume and the S3 backend, and its errors.

Keys
----
A key is 1..1024 characters of ``[A-Za-z0-9._/-]``: no ``..`` anywhere, no leading or
trailing ``/``, no empty (``//``) or ``.`` path segments. The same key names the same object
on every backend (``root/objects/<key>`` on a local volume, ``<prefix><key>`` in a bucket).
Keys under ``quarantine/`` are reserved for :meth:`BlobStore.quarantine`: they can be read,
listed (with a ``quarantine/`` prefix) and deleted, never written by :meth:`BlobStore.put`.
On a local volume a key cannot also be a "directory" of another key (``a`` and ``a/b``).
"""

from __future__ import annotations

import re
from collections.abc import AsyncIterator
from typing import Protocol, runtime_checkable

QUARANTINE = "quarantine"
MAX_KEY_CHARS = 1024
_KEY_CHARS = re.compile(r"[A-Za-z0-9._/-]*")


class StorageError(Exception):
    """Base of every blob store failure (I/O, server, configuration)."""


class BlobMissing(StorageError, KeyError):
    """The named object does not exist; ``.key`` is its key."""

    def __init__(self, key: str) -> None:
        super().__init__(key)
        self.key = key

    def __str__(self) -> str:
        return f"no object with key {self.key!r}"


class StorageFull(StorageError):
    """No room for the object (ENOSPC, quota, or the reserve floor); nothing was stored."""


class IntegrityError(StorageError):
    """A sealed object is truncated, of an unknown format, or fails authentication."""


def check_prefix(prefix: str) -> str:
    """Validate a listing prefix (a key's beginning: the key alphabet, no ``..``).

    Raises
    ------
    ValueError
        If ``prefix`` is not a string, has a character outside ``[A-Za-z0-9._/-]``,
        contains ``..``, starts with ``/`` or is longer than 1024 characters.
    """
    if not isinstance(prefix, str):
        raise ValueError(f"blob key prefix must be a str, not {type(prefix).__name__}")
    if len(prefix) > MAX_KEY_CHARS:
        raise ValueError(f"blob key prefix is longer than {MAX_KEY_CHARS} characters")
    if not _KEY_CHARS.fullmatch(prefix):
        raise ValueError(f"blob key prefix {prefix!r} has characters outside [A-Za-z0-9._/-]")
    if ".." in prefix:
        raise ValueError(f"blob key prefix {prefix!r} contains '..'")
    if prefix.startswith("/"):
        raise ValueError(f"blob key prefix {prefix!r} starts with '/'")
    return prefix


def check_key(key: str, *, writable: bool = False) -> str:
    """Validate an object key and return it unchanged.

    Parameters
    ----------
    key : str
        The key (see the module docstring for the rules).
    writable : bool
        True for :meth:`BlobStore.put`: keys under ``quarantine/`` are refused.

    Raises
    ------
    ValueError
        With a message naming the rule the key breaks.
    """
    check_prefix(key)
    if not key:
        raise ValueError("blob key is empty")
    if key.endswith("/"):
        raise ValueError(f"blob key {key!r} ends with '/'")
    if any(part in ("", ".") for part in key.split("/")):
        raise ValueError(f"blob key {key!r} has an empty or '.' path segment")
    if writable and (key == QUARANTINE or key.startswith(QUARANTINE + "/")):
        raise ValueError(f"blob key {key!r} is in the reserved {QUARANTINE}/ namespace")
    return key


def check_range(start: int, end: int) -> None:
    """Validate a byte range ``[start, end)`` (bytes; ``0 <= start <= end``).

    Raises
    ------
    ValueError
        If the bounds are not integers or are out of order or negative.
    """
    if isinstance(start, bool) or isinstance(end, bool):
        raise ValueError("byte range bounds must be int")
    if not isinstance(start, int) or not isinstance(end, int):
        raise ValueError("byte range bounds must be int")
    if start < 0 or end < start:
        raise ValueError(f"invalid byte range [{start}, {end}): need 0 <= start <= end")


def quarantine_key(key: str) -> str:
    """The key a live object gets when quarantined: ``quarantine/<key>``."""
    check_key(key, writable=True)
    return f"{QUARANTINE}/{key}"


def is_listed(key: str, prefix: str) -> bool:
    """Whether ``key`` belongs in ``list(prefix)``: quarantined keys only for their prefix."""
    if not key.startswith(prefix):
        return False
    return prefix.startswith(QUARANTINE + "/") or not key.startswith(QUARANTINE + "/")


@runtime_checkable
class BlobStore(Protocol):
    """An object store of immutable blobs named by keys (asynchronous).

    Every method validates its key first (``ValueError``). All sizes and offsets are bytes.
    """

    async def put(self, key: str, data: bytes) -> None:
        """Store ``data`` under ``key``, replacing any object there.

        Atomic (a reader sees the old object or the whole new one, never part of it) and
        durable (once this returns the object survives a crash or power loss).

        Raises
        ------
        StorageFull
            No room; nothing was stored and an existing object under ``key`` is intact.
        StorageError
            Any other failure, with the same guarantee.
        """
        ...

    async def get(self, key: str) -> bytes:
        """The whole object. Raises :class:`BlobMissing` if there is none."""
        ...

    async def get_range(self, key: str, start: int, end: int) -> bytes:
        """Bytes ``[start, end)`` of the object, shorter where the object ends first.

        Raises :class:`BlobMissing` if there is no object, ``ValueError`` for a bad range.
        """
        ...

    async def delete(self, key: str) -> None:
        """Remove the object; deleting a missing object is not an error."""
        ...

    async def exists(self, key: str) -> bool:
        """Whether an object is stored under ``key``."""
        ...

    def list(self, prefix: str = "") -> AsyncIterator[tuple[str, int]]:
        """``(key, size in bytes)`` of each object whose key starts with ``prefix``, by key.

        Quarantined objects appear only when ``prefix`` starts with ``quarantine/``.
        """
        ...

    async def quarantine(self, key: str) -> str:
        """Move the object to ``quarantine/<key>`` (out of the live namespace); return that.

        Raises :class:`BlobMissing` if there is no object.
        """
        ...

    async def free_bytes(self) -> int | None:
        """Free space available to the store in bytes, or None where unknown (S3)."""
        ...

    async def aclose(self) -> None:
        """Release connections and threads; the store is unusable afterwards."""
        ...
