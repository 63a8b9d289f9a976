"""The BlobStore contract, the same tests on the local volume and on S3 (moto)."""

from __future__ import annotations

import asyncio
import os
from collections.abc import AsyncIterator

import pytest

from file_server.storage.base import BlobMissing, BlobStore, StorageError
from tests.file_server.storage.conftest import Backend


async def _all(items: AsyncIterator[tuple[str, int]]) -> list[tuple[str, int]]:
    return [item async for item in items]


async def test_satisfies_protocol(store: BlobStore) -> None:
    assert isinstance(store, BlobStore)


async def test_put_get_overwrite_and_empty(store: BlobStore) -> None:
    await store.put("visit-1/cam-0/000001.seg", b"first")
    assert await store.get("visit-1/cam-0/000001.seg") == b"first"
    await store.put("visit-1/cam-0/000001.seg", b"second, longer")
    assert await store.get("visit-1/cam-0/000001.seg") == b"second, longer"
    await store.put("empty", b"")
    assert await store.get("empty") == b""
    big = os.urandom(3 * 1024 * 1024 + 7)
    await store.put("big.bin", big)
    assert await store.get("big.bin") == big


async def test_missing_object(store: BlobStore) -> None:
    with pytest.raises(BlobMissing) as info:
        await store.get("nope/never")
    assert info.value.key == "nope/never"
    assert "nope/never" in str(info.value)
    with pytest.raises(BlobMissing):
        await store.get_range("nope/never", 0, 10)
    with pytest.raises(BlobMissing):
        await store.get_range("nope/never", 3, 3)
    with pytest.raises(BlobMissing):
        await store.quarantine("nope/never")
    assert not await store.exists("nope/never")


async def test_get_range(store: BlobStore) -> None:
    data = bytes(range(256)) * 4
    await store.put("r", data)
    assert await store.get_range("r", 0, 10) == data[:10]
    assert await store.get_range("r", 100, 300) == data[100:300]
    assert await store.get_range("r", 1000, 5000) == data[1000:]
    assert await store.get_range("r", 1024, 2000) == b""
    assert await store.get_range("r", 5000, 6000) == b""
    assert await store.get_range("r", 7, 7) == b""
    assert await store.get_range("r", 1020, 1 << 62) == data[1020:]  # no huge allocation
    for start, end in ((-1, 4), (5, 4)):
        with pytest.raises(ValueError, match="byte range"):
            await store.get_range("r", start, end)


async def test_exists_and_idempotent_delete(store: BlobStore) -> None:
    await store.put("a/x", b"1")
    assert await store.exists("a/x")
    await store.delete("a/x")
    assert not await store.exists("a/x")
    await store.delete("a/x")  # again: no error
    await store.delete("never/was")
    with pytest.raises(BlobMissing):
        await store.get("a/x")


async def test_list_sorted_with_sizes_and_prefix(store: BlobStore) -> None:
    for key, size in (("v2/b", 3), ("v1/cam-1/2", 2), ("v1/cam-0/1", 1), ("v1-x", 4)):
        await store.put(key, b"z" * size)
    assert await _all(store.list()) == [
        ("v1-x", 4),
        ("v1/cam-0/1", 1),
        ("v1/cam-1/2", 2),
        ("v2/b", 3),
    ]
    assert await _all(store.list("v1/")) == [("v1/cam-0/1", 1), ("v1/cam-1/2", 2)]
    assert await _all(store.list("v1/cam-1")) == [("v1/cam-1/2", 2)]
    assert await _all(store.list("v1")) == [("v1-x", 4), ("v1/cam-0/1", 1), ("v1/cam-1/2", 2)]
    assert await _all(store.list("zzz")) == []


async def test_quarantine_moves_out_of_live_namespace(store: BlobStore) -> None:
    await store.put("v1/seg-7", b"suspect")
    await store.put("v1/seg-8", b"fine")
    new_key = await store.quarantine("v1/seg-7")
    assert new_key == "quarantine/v1/seg-7"
    assert not await store.exists("v1/seg-7")
    assert await store.get(new_key) == b"suspect"
    assert await _all(store.list()) == [("v1/seg-8", 4)]
    assert await _all(store.list("quarantine/")) == [("quarantine/v1/seg-7", 7)]
    with pytest.raises(ValueError, match="reserved"):
        await store.put("quarantine/v1/seg-7", b"x")
    with pytest.raises(ValueError, match="reserved"):
        await store.quarantine(new_key)
    await store.delete(new_key)
    assert await _all(store.list("quarantine/")) == []


async def test_interrupted_put_leaves_nothing(backend: Backend) -> None:
    store = backend.store
    await store.put("keep", b"old content")
    before = await backend.raw_names()
    payload = os.urandom(256 * 1024)
    with backend.failing_puts():
        with pytest.raises(StorageError):
            await store.put("new", payload)
        with pytest.raises(StorageError):
            await store.put("keep", payload)  # an overwrite that fails
    assert not await store.exists("new")
    assert await store.get("keep") == b"old content"
    assert await backend.raw_names() == before  # no partial object, no temporary
    await store.put("new", payload)  # the store still works
    assert await store.get("new") == payload


async def test_concurrent_puts_of_different_keys(store: BlobStore) -> None:
    blobs = {f"v/{i % 4}/seg-{i:03d}": os.urandom(1000 + i) for i in range(40)}
    await asyncio.gather(*(store.put(k, v) for k, v in blobs.items()))
    got = await asyncio.gather(*(store.get(k) for k in blobs))
    assert dict(zip(blobs, got, strict=True)) == blobs
    assert await _all(store.list()) == sorted((k, len(v)) for k, v in blobs.items())


BAD_KEYS = [
    "",
    "/abs",
    "a/../b",
    "..",
    "a..b",
    "a//b",
    "a/./b",
    "./a",
    "dir/",
    "sp ace",
    "tab\t",
    "new\nline",
    "back\\slash",
    "colon:x",
    "tilde~1.tmp",
    "naïve",
    "x" * 1025,
]


@pytest.mark.parametrize("key", BAD_KEYS, ids=lambda k: repr(k)[:20])
async def test_invalid_keys_refused(store: BlobStore, key: str) -> None:
    for call in (
        store.put(key, b"x"),
        store.get(key),
        store.get_range(key, 0, 1),
        store.delete(key),
        store.exists(key),
        store.quarantine(key),
    ):
        with pytest.raises(ValueError, match="blob key"):
            await call
    assert await _all(store.list()) == []


@pytest.mark.parametrize("prefix", ["/x", "a/../", "a b", ".."])
async def test_invalid_list_prefix_refused(store: BlobStore, prefix: str) -> None:
    with pytest.raises(ValueError, match="blob key prefix"):
        await _all(store.list(prefix))


async def test_free_bytes(backend: Backend) -> None:
    free = await backend.store.free_bytes()
    if backend.name == "s3":
        assert free is None
    else:
        assert isinstance(free, int) and free > 0
