"""The file server's blob store: one interface, a local volume or an S3 bucket, sealed objects.

``open_store("/srv/telemed/storage")`` or ``open_store("s3://bucket/prefix?endpoint=...")``
gives a :class:`BlobStore`; objects are sealed with :func:`seal_object` before ``put``.
"""

from __future__ import annotations

import os
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

from file_server.storage.base import (
    BlobMissing,
    BlobStore,
    IntegrityError,
    StorageError,
    StorageFull,
)
from file_server.storage.local import LocalVolume
from file_server.storage.sealing import open_object, seal_object, sha256_hex

__all__ = [
    "BlobMissing",
    "BlobStore",
    "IntegrityError",
    "LocalVolume",
    "StorageError",
    "StorageFull",
    "open_object",
    "open_store",
    "seal_object",
    "sha256_hex",
]


def open_store(target: str | os.PathLike[str], *, reserve_bytes: int = 0) -> BlobStore:
    """Open the blob store named by a path or an ``s3://`` URL.

    Parameters
    ----------
    target : str or PathLike
        A directory (or ``file:///dir``) for a :class:`LocalVolume`, e.g. the file server
        settings' ``resolved_storage_dir``; or
        ``s3://BUCKET[/PREFIX][?endpoint=http://host:9000&region=us-east-1]`` for an
        :class:`~file_server.storage.s3.S3Store` with the credentials in
        ``AWS_ACCESS_KEY_ID`` / ``AWS_SECRET_ACCESS_KEY`` (region default: ``AWS_REGION``,
        ``AWS_DEFAULT_REGION``, else ``us-east-1``).
    reserve_bytes : int
        The local volume's free-space floor in bytes (ignored for S3).

    Raises
    ------
    ValueError
        For an unknown URL scheme, an S3 URL without a bucket, or missing credentials.
    """
    text = os.fspath(target)
    url = urlsplit(text)
    if url.scheme in ("", "file"):
        return LocalVolume(Path(url.path if url.scheme else text), reserve_bytes=reserve_bytes)
    if url.scheme != "s3":
        raise ValueError(f"unknown blob store scheme {url.scheme!r} (a path, file:// or s3://)")
    if not url.netloc:
        raise ValueError("s3:// store URL names no bucket")
    query = {k: v[-1] for k, v in parse_qs(url.query).items()}
    access, secret = os.environ.get("AWS_ACCESS_KEY_ID"), os.environ.get("AWS_SECRET_ACCESS_KEY")
    if not access or not secret:
        raise ValueError("s3:// store needs AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY set")
    from file_server.storage.s3 import S3Store  # botocore only where S3 is used

    region = (
        query.get("region")
        or os.environ.get("AWS_REGION")
        or os.environ.get("AWS_DEFAULT_REGION")
        or "us-east-1"
    )
    return S3Store(
        url.netloc, query.get("endpoint"), region, access, secret, prefix=url.path.strip("/")
    )
