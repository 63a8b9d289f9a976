"""A small throughput measurement of a blob store with sealed objects (for benchmarks)."""

from __future__ import annotations

import os
import time
import uuid
from collections.abc import Iterable

from file_server.storage.base import BlobStore, IntegrityError
from file_server.storage.sealing import KEY_BYTES, open_object, seal_object

MB = 1_000_000


async def measure_write_read(
    store: BlobStore, sizes: Iterable[int], *, count: int = 16
) -> dict[int, dict[str, float]]:
    """Write then read back ``count`` sealed objects of each size; report MB/s.

    Write time covers sealing and ``put`` (durable); read time covers ``get`` and opening.
    Objects go under ``bench/<random>/`` and are deleted afterwards. Throughput counts
    plaintext bytes, MB = 10**6 bytes. Sequential: one request at a time.

    Parameters
    ----------
    store : BlobStore
        The store to measure.
    sizes : iterable of int
        Plaintext object sizes in bytes.
    count : int
        Objects per size.

    Returns
    -------
    dict
        ``{size: {"objects": n, "write_MBps": w, "read_MBps": r}}``.
    """
    if count < 1:
        raise ValueError("count must be >= 1")
    kek = os.urandom(KEY_BYTES)
    run = f"bench/{uuid.uuid4().hex}"
    visit = "bench"
    results: dict[int, dict[str, float]] = {}
    for size in sizes:
        payload = os.urandom(size)
        keys = [f"{run}/{size}-{i}" for i in range(count)]
        t0 = time.perf_counter()
        for key in keys:
            await store.put(key, seal_object(kek, key, visit, payload))
        t1 = time.perf_counter()
        for key in keys:
            if open_object(kek, key, visit, await store.get(key)) != payload:
                raise IntegrityError(f"read back {key!r} differs from what was written")
        t2 = time.perf_counter()
        for key in keys:
            await store.delete(key)
        total = size * count / MB
        results[size] = {
            "objects": float(count),
            "write_MBps": total / max(t1 - t0, 1e-9),
            "read_MBps": total / max(t2 - t1, 1e-9),
        }
    return results
