"""What only the S3 backend does: error mapping, the Content-MD5 on every put."""

from __future__ import annotations

import base64
import hashlib
from typing import Any

import pytest
from botocore.exceptions import ClientError

from file_server.storage.base import BlobMissing, StorageError, StorageFull
from file_server.storage.s3 import S3Store
from tests.file_server.storage.conftest import Backend


def _client_error(code: str, status: int) -> ClientError:
    response: Any = {"Error": {"Code": code}, "ResponseMetadata": {"HTTPStatusCode": status}}
    return ClientError(response, "PutObject")


@pytest.mark.parametrize(
    ("code", "status", "kind"),
    [
        ("NoSuchKey", 404, BlobMissing),
        ("QuotaExceeded", 403, StorageFull),
        ("XMinioStorageFull", 507, StorageFull),
        ("", 507, StorageFull),
        ("AccessDenied", 403, StorageError),
        ("InternalError", 500, StorageError),
    ],
)
def test_error_mapping(code: str, status: int, kind: type[StorageError]) -> None:
    store = S3Store("bucket", "http://127.0.0.1:1", "us-east-1", "id", "secret")
    err = store._error("put", "v/seg", _client_error(code, status))
    assert type(err) is kind
    if kind is not BlobMissing:
        assert "v/seg" in str(err)


async def test_put_sends_content_md5(s3_backend: Backend) -> None:
    store = s3_backend.store
    assert isinstance(store, S3Store)
    s3 = await store._s3()
    seen: list[str] = []

    def capture(request: Any, **_: Any) -> None:
        value = request.headers["Content-MD5"]
        seen.append(value.decode() if isinstance(value, bytes) else value)

    s3.meta.events.register("before-send.s3.PutObject", capture)
    try:
        await store.put("v/seg", b"payload")
    finally:
        s3.meta.events.unregister("before-send.s3.PutObject", capture)
    assert seen == [
        base64.b64encode(hashlib.md5(b"payload", usedforsecurity=False).digest()).decode()
    ]
