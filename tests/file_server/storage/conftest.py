"""Fixtures of the blob store tests: one ``backend`` fixture, run against both stores.

``backend`` is a :class:`Backend`: the store, a way to break the puts made inside a block
(the local volume's temp-file write fails half-way; the S3 upload's connection drops
half-way through the body) and a view of everything physically under the store.
"""

from __future__ import annotations

import asyncio
import errno
import io
import os
import uuid
from collections.abc import AsyncIterator, Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractContextManager, contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from aiobotocore.session import get_session
from moto.server import ThreadedMotoServer

from file_server.storage import local
from file_server.storage.base import BlobStore
from file_server.storage.local import LocalVolume
from file_server.storage.s3 import S3Store

BUCKET = "telemed-test"
CREDENTIALS = {"aws_access_key_id": "testing", "aws_secret_access_key": "testing"}


@dataclass
class Backend:
    """A store under test and its backend-specific hooks."""

    name: str
    store: BlobStore
    failing_puts: Callable[[], AbstractContextManager[None]]
    raw_names: Callable[[], Any]  # async () -> set[str]: all files / bucket keys, raw


@pytest.fixture(scope="session")
def s3_endpoint() -> Iterator[str]:
    """A real S3 API server on loopback: moto's server mode (``moto.server.ThreadedMotoServer``).

    moto implements the S3 REST protocol in-process (werkzeug, a thread); the store talks to
    it over HTTP exactly as to MinIO or Ceph RGW. One server per test session, one bucket;
    each test gets its own key prefix.
    """
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    url = f"http://{host}:{port}"

    async def make_bucket() -> None:
        async with get_session().create_client(
            "s3", endpoint_url=url, region_name="us-east-1", **CREDENTIALS
        ) as s3:
            await s3.create_bucket(Bucket=BUCKET)

    # A thread of its own: the first test to ask may already be inside an event loop.
    with ThreadPoolExecutor(1) as pool:
        pool.submit(asyncio.run, make_bucket()).result()
    try:
        yield url
    finally:
        server.stop()


class _DroppedUpload(io.BytesIO):
    """A request body that fails after its first chunk, as when the connection drops."""

    def read(self, size: int | None = -1) -> bytes:
        if self.tell() > 0:
            raise ConnectionResetError(errno.ECONNRESET, "connection reset (simulated)")
        return super().read(min(size, 1024) if size and size > 0 else 1024)


def _local_backend(root: Path, monkeypatch: pytest.MonkeyPatch) -> Backend:
    store = LocalVolume(root)

    @contextmanager
    def failing_puts() -> Iterator[None]:
        def half_then_fail(fd: int, data: bytes) -> None:
            os.write(fd, data[: len(data) // 2])
            raise OSError(errno.EIO, "Input/output error (simulated)")

        with monkeypatch.context() as m:
            m.setattr(local, "_write_all", half_then_fail)
            yield

    def walk() -> set[str]:
        return {p.relative_to(root).as_posix() for p in root.rglob("*") if p.is_file()}

    async def raw_names() -> set[str]:
        return await asyncio.to_thread(walk)

    return Backend("local", store, failing_puts, raw_names)


async def _s3_backend(endpoint: str) -> Backend:
    prefix = f"t-{uuid.uuid4().hex[:12]}"
    store = S3Store(
        BUCKET,
        endpoint,
        "us-east-1",
        CREDENTIALS["aws_access_key_id"],
        CREDENTIALS["aws_secret_access_key"],
        prefix=prefix,
        max_attempts=1,
    )
    s3 = await store._s3()

    @contextmanager
    def failing_puts() -> Iterator[None]:
        def drop(request: Any, **_: Any) -> None:
            request.body = _DroppedUpload(request.body.getvalue())

        s3.meta.events.register("before-send.s3.PutObject", drop)
        try:
            yield
        finally:
            s3.meta.events.unregister("before-send.s3.PutObject", drop)

    async def raw_names() -> set[str]:
        names: set[str] = set()
        async for page in s3.get_paginator("list_objects_v2").paginate(
            Bucket=BUCKET, Prefix=f"{prefix}/"
        ):
            names.update(item["Key"][len(prefix) + 1 :] for item in page.get("Contents", ()))
        uploads = await s3.list_multipart_uploads(Bucket=BUCKET, Prefix=f"{prefix}/")
        names.update(f"upload:{u['Key']}" for u in uploads.get("Uploads", ()))
        return names

    return Backend("s3", store, failing_puts, raw_names)


@pytest.fixture(params=["local", "s3"])
async def backend(
    request: pytest.FixtureRequest, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> AsyncIterator[Backend]:
    """Each test using it runs twice: on a :class:`LocalVolume` and on an :class:`S3Store`."""
    if request.param == "local":
        made = _local_backend(tmp_path / "volume", monkeypatch)
    else:
        made = await _s3_backend(request.getfixturevalue("s3_endpoint"))
    try:
        yield made
    finally:
        await made.store.aclose()


@pytest.fixture
async def s3_backend(s3_endpoint: str) -> AsyncIterator[Backend]:
    """The S3 backend alone (for S3-specific tests)."""
    made = await _s3_backend(s3_endpoint)
    try:
        yield made
    finally:
        await made.store.aclose()


@pytest.fixture
def store(backend: Backend) -> BlobStore:
    """The store of :func:`backend`."""
    return backend.store
