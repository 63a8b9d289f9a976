"""The blob store in an S3 bucket: MinIO, Ceph RGW or a cloud provider's.

Client: ``aiobotocore`` (botocore, AWS's own request signing, retries and error model, on
aiohttp). Chosen over ``obstore`` because botocore is what every S3-compatible server is
tested against, its error codes (``NoSuchKey``, ``QuotaExceeded``, ``XMinioStorageFull``)
reach us unchanged, and the same library drives the bucket in the tests (moto).

``put`` is one PutObject with a Content-MD5 (a body damaged or cut short in transit is
refused by the server; S3 makes an object visible only whole), ``get_range`` sends a Range
header, ``quarantine`` is CopyObject then DeleteObject, ``list`` pages ListObjectsV2. Request
checksums other than Content-MD5 are sent only where required, for servers that predate
them. Keys are stored as ``<prefix><key>``.
"""

from __future__ import annotations

import asyncio
import base64
import hashlib
from collections.abc import AsyncIterator
from contextlib import AsyncExitStack
from typing import Any

from aiobotocore.config import AioConfig
from aiobotocore.session import get_session
from botocore.exceptions import BotoCoreError, ClientError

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

_MISSING_CODES = frozenset({"NoSuchKey", "404", "NotFound"})
_FULL_CODES = frozenset({"QuotaExceeded", "XMinioStorageFull", "XMinioAdminBucketQuotaExceeded"})
_HTTP_INSUFFICIENT_STORAGE = 507


def _code(exc: ClientError) -> tuple[str, int]:
    err: dict[str, Any] = exc.response.get("Error", {})
    meta: dict[str, Any] = exc.response.get("ResponseMetadata", {})
    return str(err.get("Code", "")), int(meta.get("HTTPStatusCode", 0))


def _content_md5(data: bytes) -> str:
    return base64.b64encode(hashlib.md5(data, usedforsecurity=False).digest()).decode("ascii")


class S3Store:
    """A :class:`~file_server.storage.base.BlobStore` in an S3 bucket.

    Parameters
    ----------
    bucket : str
        The bucket (it must exist).
    endpoint_url : str or None
        The server, e.g. ``http://minio:9000``; None for AWS itself. With an endpoint,
        path-style addressing is used (what MinIO and Ceph RGW expect).
    region : str
        The signing region (``us-east-1`` for most self-hosted servers).
    access_key, secret_key : str
        The credentials.
    prefix : str
        Prepended to every key (``"telemed/"``; a missing trailing ``/`` is added).
    max_attempts : int
        Tries per request (botocore's "standard" retry mode, with backoff).
    """

    def __init__(
        self,
        bucket: str,
        endpoint_url: str | None,
        region: str,
        access_key: str,
        secret_key: str,
        prefix: str = "",
        *,
        max_attempts: int = 4,
    ) -> None:
        if not bucket:
            raise ValueError("S3 bucket name is empty")
        prefix = prefix.strip("/")
        if prefix:
            check_key(prefix)
            prefix += "/"
        self.bucket = bucket
        self.prefix = prefix
        self._endpoint_url = endpoint_url
        self._client_args: dict[str, Any] = {
            "endpoint_url": endpoint_url,
            "region_name": region,
            "aws_access_key_id": access_key,
            "aws_secret_access_key": secret_key,
            "config": AioConfig(
                s3={"addressing_style": "path" if endpoint_url else "auto"},
                retries={"max_attempts": max_attempts, "mode": "standard"},
                connect_timeout=10,
                read_timeout=60,
                request_checksum_calculation="when_required",
                response_checksum_validation="when_required",
            ),
        }
        self._stack = AsyncExitStack()
        self._client: Any = None
        self._lock = asyncio.Lock()

    def __repr__(self) -> str:
        return f"S3Store(bucket={self.bucket!r}, prefix={self.prefix!r})"

    async def _s3(self) -> Any:
        """The client, created on first use (inside the running loop)."""
        if self._client is None:
            async with self._lock:
                if self._client is None:
                    ctx = get_session().create_client("s3", **self._client_args)
                    self._client = await self._stack.enter_async_context(ctx)
        return self._client

    def _name(self, key: str) -> str:
        return self.prefix + key

    def _error(self, op: str, key: str, exc: Exception) -> StorageError:
        if isinstance(exc, ClientError):
            code, status = _code(exc)
            if code in _MISSING_CODES:
                return BlobMissing(key)
            if code in _FULL_CODES or status == _HTTP_INSUFFICIENT_STORAGE:
                return StorageFull(f"{op} {key!r}: bucket full ({code or status})")
            return StorageError(f"{op} {key!r} failed: S3 {code or status}")
        return StorageError(f"{op} {key!r} failed: {exc}")

    async def put(self, key: str, data: bytes) -> None:
        """Store ``data`` (one PutObject with Content-MD5: atomic, durable once acknowledged)."""
        check_key(key, writable=True)
        data = bytes(data)
        s3 = await self._s3()
        try:
            await s3.put_object(
                Bucket=self.bucket,
                Key=self._name(key),
                Body=data,
                ContentMD5=_content_md5(data),
                ContentType="application/octet-stream",
            )
        except (ClientError, BotoCoreError) as exc:
            raise self._error("put", key, exc) from exc

    async def _read(self, key: str, **extra: str) -> bytes:
        s3 = await self._s3()
        try:
            resp = await s3.get_object(Bucket=self.bucket, Key=self._name(key), **extra)
            async with resp["Body"] as stream:
                data: bytes = await stream.read()
        except (ClientError, BotoCoreError) as exc:
            raise self._error("get", key, exc) from exc
        return data

    async def get(self, key: str) -> bytes:
        """The whole object; :class:`BlobMissing` if absent."""
        check_key(key)
        return await self._read(key)

    async def get_range(self, key: str, start: int, end: int) -> bytes:
        """Bytes ``[start, end)`` (a Range request; shorter past the object's end)."""
        check_key(key)
        check_range(start, end)
        if start == end:  # HTTP cannot ask for no bytes; still report a missing object
            if not await self.exists(key):
                raise BlobMissing(key)
            return b""
        try:
            return await self._read(key, Range=f"bytes={start}-{end - 1}")
        except StorageError as exc:
            cause = exc.__cause__
            if isinstance(cause, ClientError) and _code(cause)[0] == "InvalidRange":
                return b""  # start at or past the end of an existing object
            raise

    async def delete(self, key: str) -> None:
        """DeleteObject (S3 deletes are idempotent)."""
        check_key(key)
        s3 = await self._s3()
        try:
            await s3.delete_object(Bucket=self.bucket, Key=self._name(key))
        except (ClientError, BotoCoreError) as exc:
            raise self._error("delete", key, exc) from exc

    async def exists(self, key: str) -> bool:
        """HeadObject."""
        check_key(key)
        s3 = await self._s3()
        try:
            await s3.head_object(Bucket=self.bucket, Key=self._name(key))
        except (ClientError, BotoCoreError) as exc:
            err = self._error("exists", key, exc)
            if isinstance(err, BlobMissing):
                return False
            raise err from exc
        return True

    async def quarantine(self, key: str) -> str:
        """CopyObject to ``quarantine/<key>``, then DeleteObject of the original.

        Not atomic: a crash between the two leaves both copies; quarantining again (or a
        second scrub) finishes the move.
        """
        new_key = quarantine_key(key)
        s3 = await self._s3()
        try:
            await s3.copy_object(
                Bucket=self.bucket,
                Key=self._name(new_key),
                CopySource={"Bucket": self.bucket, "Key": self._name(key)},
            )
        except (ClientError, BotoCoreError) as exc:
            raise self._error("quarantine", key, exc) from exc
        await self.delete(key)
        return new_key

    async def free_bytes(self) -> int | None:
        """Unknown for S3: None."""
        return None

    async def aclose(self) -> None:
        """Close the client's connection pool."""
        await self._stack.aclose()
        self._client = None

    async def list(self, prefix: str = "") -> AsyncIterator[tuple[str, int]]:
        """``(key, size in bytes)`` under ``prefix`` (ListObjectsV2 pages), sorted by key."""
        check_prefix(prefix)
        s3 = await self._s3()
        paginator = s3.get_paginator("list_objects_v2")
        cut = len(self.prefix)
        try:
            async for page in paginator.paginate(Bucket=self.bucket, Prefix=self._name(prefix)):
                for item in page.get("Contents", ()):
                    key = str(item["Key"])[cut:]
                    if is_listed(key, prefix):
                        yield key, int(item["Size"])
        except (ClientError, BotoCoreError) as exc:
            raise self._error("list", prefix, exc) from exc
