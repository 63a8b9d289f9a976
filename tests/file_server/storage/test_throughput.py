"""Smoke test of the throughput measurement, on both backends."""

from __future__ import annotations

from file_server.storage.base import BlobStore
from file_server.storage.throughput import measure_write_read


async def test_measure_write_read(store: BlobStore) -> None:
    result = await measure_write_read(store, [1024, 65536], count=2)
    assert set(result) == {1024, 65536}
    for row in result.values():
        assert row["write_MBps"] > 0 and row["read_MBps"] > 0
    assert [item async for item in store.list()] == []  # cleaned up
