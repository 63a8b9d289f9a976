"""Scrubbing stored objects against the database's records, on both backends."""

from __future__ import annotations

import json
import os

from file_server.storage.base import BlobStore
from file_server.storage.scrub import ObjectRecord, ScrubReport, scrub
from file_server.storage.sealing import OVERHEAD_BYTES, seal_object, sha256_hex

KEK = os.urandom(32)
VISIT = "visit-7"


async def _stored_set(store: BlobStore, n: int = 5) -> list[ObjectRecord]:
    records = []
    for i in range(n):
        plaintext = os.urandom(500 + i)
        key, oid = f"{VISIT}/camera-0/{i:06d}.seg", f"seg-{i}"
        await store.put(key, seal_object(KEK, oid, VISIT, plaintext))
        records.append(ObjectRecord(key, oid, VISIT, sha256_hex(plaintext), len(plaintext)))
    return records


async def test_healthy_set_has_no_findings(store: BlobStore) -> None:
    records = await _stored_set(store)
    report = await scrub(store, KEK, records)
    assert report.as_json() == {
        "objects": 5,
        "bytes": sum(r.size + OVERHEAD_BYTES for r in records),
        "corrupt": [],
        "missing": [],
    }
    json.dumps(report.as_json())


async def test_flipped_bit_is_corrupt_and_quarantined(store: BlobStore) -> None:
    records = await _stored_set(store)
    bad = records[2].key
    damaged = bytearray(await store.get(bad))
    damaged[len(damaged) // 2] ^= 0x10
    await store.put(bad, bytes(damaged))
    report = await scrub(store, KEK, records)
    assert report.corrupt == [bad]
    assert report.missing == []
    assert report.objects == 5
    assert not await store.exists(bad)
    assert await store.get(f"quarantine/{bad}") == bytes(damaged)
    # The healthy ones are untouched.
    for record in records:
        if record.key != bad:
            assert await store.exists(record.key)


async def test_deleted_object_is_missing(store: BlobStore) -> None:
    records = await _stored_set(store)
    await store.delete(records[0].key)
    report = await scrub(store, KEK, records)
    assert report == ScrubReport(
        objects=4, bytes=report.bytes, corrupt=[], missing=[records[0].key]
    )


async def test_wrong_digest_in_record_is_corrupt(store: BlobStore) -> None:
    records = await _stored_set(store, 2)
    wrong = ObjectRecord(records[1].key, records[1].object_id, VISIT, "0" * 64, records[1].size)
    report = await scrub(store, KEK, [records[0], wrong])
    assert report.corrupt == [wrong.key]
    assert await store.exists(f"quarantine/{wrong.key}")


async def test_object_under_another_visit_is_corrupt(store: BlobStore) -> None:
    records = await _stored_set(store, 1)
    moved = ObjectRecord(records[0].key, records[0].object_id, "visit-8", records[0].sha256, 0)
    report = await scrub(store, KEK, [moved])
    assert report.corrupt == [moved.key]
