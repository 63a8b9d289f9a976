"""The robot's spool: round trip, restarts, acknowledgement, tampering, manifest, size bound."""

from __future__ import annotations

import hashlib
import logging
import os
import re
import sqlite3
import stat
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path

import pytest

from robot_client.pipeline import EncodedUnit
from robot_client.spool import DB_NAME, Spool, SpoolError, SpoolFull, SpoolTampered

KEY = bytes(range(32))
T0 = 1_800_000_000.25


def unit(stream: str = "camera-1", index: int = 0, size: int = 100) -> EncodedUnit:
    data = bytes((index * 7 + i) % 256 for i in range(size)) + stream.encode()
    return EncodedUnit(stream, index, data, index % 10 == 0, T0 + index / 10)


@pytest.fixture
def spool(tmp_path: Path) -> Iterator[Spool]:
    s = Spool(tmp_path / "spool", KEY)
    yield s
    s.close()


def test_round_trip_and_idempotence(spool: Spool) -> None:
    units = [unit("camera-1", i) for i in range(3)] + [unit("camera-2", 0)]
    for u in units:
        spool.put_unit("cap-1", u)
    spool.put_unit("cap-1", units[0])  # the same unit again: no-op
    assert list(spool.pending("cap-1")) == [
        ("camera-1", 0),
        ("camera-1", 1),
        ("camera-1", 2),
        ("camera-2", 0),
    ]
    assert list(spool.pending("cap-1", "camera-2")) == [("camera-2", 0)]
    assert list(spool.pending("cap-other")) == []
    for u in units:
        assert spool.load("cap-1", u.stream, u.index) == u
    with pytest.raises(SpoolError, match="another unit"):
        spool.put_unit("cap-1", EncodedUnit("camera-1", 1, b"different", False, T0))
    with pytest.raises(SpoolError, match="no unit"):
        spool.load("cap-1", "camera-3", 0)


def test_payloads_sealed_on_disk(spool: Spool) -> None:
    secret = b"PLAINTEXT-MARKER" * 20
    spool.put_unit("cap-1", EncodedUnit("camera-1", 0, secret, True, T0))
    spool.put_record("cap-1", "distance", {"note": "PLAINTEXT-MARKER"})
    for name in os.listdir(spool.path):
        assert b"PLAINTEXT-MARKER" not in (spool.path / name).read_bytes()


def test_restart_survival(tmp_path: Path) -> None:
    path = tmp_path / "spool"
    first = Spool(path, KEY)
    for i in range(5):
        first.put_unit("cap-1", unit("camera-3", i))
    rid = first.put_record("cap-1", "distance", {"distance_mm": 601.5})
    first.bind("cap-1", "visit-9")
    first.acknowledge("cap-1", "camera-3", [0, 1])
    used = first.used_bytes()
    first.close()  # the daemon restarts
    again = Spool(path, KEY)
    assert list(again.pending("cap-1")) == [("camera-3", 2), ("camera-3", 3), ("camera-3", 4)]
    assert again.load("cap-1", "camera-3", 4) == unit("camera-3", 4)
    assert list(again.pending_records("cap-1")) == [(rid, "distance", {"distance_mm": 601.5})]
    assert again.visit_of("cap-1") == "visit-9" and again.capture_of("visit-9") == "cap-1"
    assert again.used_bytes() == used
    assert again.captures() == ["cap-1"]
    again.close()
    with pytest.raises(SpoolError, match="another device key"):
        Spool(path, bytes(32))


def test_acknowledge_semantics(spool: Spool) -> None:
    for i in range(4):
        spool.put_unit("cap-1", unit("camera-1", i))
    before = spool.used_bytes()
    assert spool.acknowledge("cap-1", "camera-1", [1, 2, 99]) == 2
    assert spool.acknowledge("cap-1", "camera-1", iter([2, 3])) == 1  # 2 already
    assert spool.acknowledge("cap-1", "camera-2", [0]) == 0
    assert spool.acknowledge("cap-1", "camera-1", []) == 0
    assert list(spool.pending("cap-1")) == [("camera-1", 0)]
    assert spool.used_bytes() < before
    with pytest.raises(SpoolError, match="acknowledged"):
        spool.load("cap-1", "camera-1", 1)
    spool.put_unit("cap-1", unit("camera-1", 1))  # re-put after ack: stays acknowledged
    assert list(spool.pending("cap-1")) == [("camera-1", 0)]
    spool.bind("cap-1", "v-1")
    frames = spool.manifest("v-1")["streams"][0]["frames"]
    assert [f["index"] for f in frames] == [0, 1, 2, 3]  # metadata kept for the manifest


def _db(spool: Spool) -> sqlite3.Connection:
    return sqlite3.connect(spool.path / DB_NAME, isolation_level=None)


def test_tampering_detected(spool: Spool) -> None:
    for i in range(3):
        spool.put_unit("cap-1", unit("camera-1", i))
    db = _db(spool)
    (payload,) = db.execute("SELECT payload FROM units WHERE idx = 0").fetchone()
    flipped = bytearray(payload)
    flipped[len(flipped) // 2] ^= 1
    db.execute("UPDATE units SET payload = ? WHERE idx = 0", (bytes(flipped),))
    with pytest.raises(SpoolTampered):
        spool.load("cap-1", "camera-1", 0)
    # a sealed payload moved to another row does not open there
    (other,) = db.execute("SELECT payload FROM units WHERE idx = 2").fetchone()
    db.execute("UPDATE units SET payload = ? WHERE idx = 1", (other,))
    with pytest.raises(SpoolTampered):
        spool.load("cap-1", "camera-1", 1)
    # metadata changed: the key flag, the capture time, the digest
    db.execute("UPDATE units SET key = 1 - key WHERE idx = 2")
    with pytest.raises(SpoolTampered):
        spool.load("cap-1", "camera-1", 2)
    db.execute("UPDATE units SET key = 1 - key, captured_at = captured_at + 1 WHERE idx = 2")
    with pytest.raises(SpoolTampered):
        spool.load("cap-1", "camera-1", 2)
    db.execute("UPDATE units SET captured_at = captured_at - 1, sha256 = ? WHERE idx = 2", (b"x",))
    with pytest.raises(SpoolTampered, match="SHA-256"):
        spool.load("cap-1", "camera-1", 2)
    rid = spool.put_record("cap-1", "distance", {"distance_mm": 600.0})
    db.execute("UPDATE records SET kind = 'wound' WHERE id = ?", (rid,))
    with pytest.raises(SpoolTampered):
        list(spool.pending_records("cap-1"))
    db.close()


ISO_Z = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{6}Z$")


def test_manifest_format(spool: Spool) -> None:
    for stream in ("camera-2", "camera-4", "camera-1", "camera-3"):
        for i in (2, 0, 1):
            spool.put_unit("cap-1", unit(stream, i))
    spool.put_unit("cap-2", unit("camera-1", 7))  # another capture: not in this visit
    spool.bind("cap-1", "visit-1")
    spool.acknowledge("cap-1", "camera-2", [0, 1, 2])
    got = spool.manifest("visit-1")
    assert set(got) == {"visit", "streams"} and got["visit"] == "visit-1"
    assert [s["stream"] for s in got["streams"]] == ["camera-1", "camera-2", "camera-3", "camera-4"]
    for s in got["streams"]:
        assert set(s) == {"stream", "frames"}
        assert [f["index"] for f in s["frames"]] == [0, 1, 2]
        for f in s["frames"]:
            assert set(f) == {"index", "captured_at", "key", "sha256"}
            u = unit(s["stream"], f["index"])
            assert ISO_Z.match(f["captured_at"])
            parsed = datetime.fromisoformat(f["captured_at"].replace("Z", "+00:00"))
            assert parsed.timestamp() == pytest.approx(u.captured_at, abs=1e-6)
            assert f["key"] is u.key
            assert f["sha256"] == hashlib.sha256(u.data).hexdigest()
    with pytest.raises(SpoolError, match="no capture"):
        spool.manifest("visit-unknown")


def test_bind_rules(spool: Spool) -> None:
    assert spool.visit_of("cap-1") is None and spool.capture_of("v") is None
    spool.bind("cap-1", "v-1")
    spool.bind("cap-1", "v-1")  # idempotent
    with pytest.raises(SpoolError, match="bound to visit"):
        spool.bind("cap-1", "v-2")
    with pytest.raises(SpoolError, match="another capture"):
        spool.bind("cap-2", "v-1")


def test_records(spool: Spool) -> None:
    a = spool.put_record("cap-1", "distance", {"distance_mm": 600.1, "interval_mm": [599, 601]})
    b = spool.put_record("cap-1", "wound-report", {"area_mm2": 707.0})
    spool.put_record("cap-2", "sensors", {"t": 1})
    assert [r[:2] for r in spool.pending_records("cap-1")] == [(a, "distance"), (b, "wound-report")]
    assert spool.acknowledge_record(a) is True
    assert spool.acknowledge_record(a) is False
    assert [r[0] for r in spool.pending_records("cap-1")] == [b]


def test_size_bound_and_near_full_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    spool = Spool(tmp_path / "small", KEY, max_bytes=1000)
    caplog.set_level(logging.WARNING, logger="robot_client.spool")
    spool.put_unit("cap-1", unit("camera-1", 0, size=400))
    assert not spool.near_full
    spool.put_unit("cap-1", unit("camera-1", 1, size=430))
    assert spool.used_bytes() > 900 and spool.near_full
    assert spool.near_full  # asked again: still one warning
    warnings = [r for r in caplog.records if "full" in r.getMessage()]
    assert len(warnings) == 1
    with pytest.raises(SpoolFull):
        spool.put_unit("cap-1", unit("camera-1", 2, size=200))
    assert list(spool.pending("cap-1")) == [("camera-1", 0), ("camera-1", 1)]  # nothing lost
    spool.acknowledge("cap-1", "camera-1", [0])
    assert not spool.near_full
    spool.put_unit("cap-1", unit("camera-1", 2, size=200))  # room again
    spool.close()


def test_permissions(spool: Spool) -> None:
    spool.put_unit("cap-1", unit())
    assert stat.S_IMODE(spool.path.stat().st_mode) == 0o700
    files = list(spool.path.iterdir())
    assert files
    for f in files:
        assert stat.S_IMODE(f.stat().st_mode) == 0o600, f.name


def test_metadata_only(spool: Spool) -> None:
    spool.put_unit("cap-1", unit("camera-1", 0))
    spool.bind("cap-1", "v-1")
    meta = Spool.open_metadata(spool.path)
    try:
        assert meta.manifest("v-1") == spool.manifest("v-1")
        assert list(meta.pending("cap-1")) == [("camera-1", 0)]
        with pytest.raises(SpoolError, match="without its key"):
            meta.load("cap-1", "camera-1", 0)
        with pytest.raises(SpoolError, match="without its key"):
            meta.put_unit("cap-1", unit("camera-1", 1))
    finally:
        meta.close()
    with pytest.raises(SpoolError, match="no spool"):
        Spool.open_metadata(spool.path.parent / "nowhere")
    with pytest.raises(SpoolError, match="32 bytes"):
        Spool(spool.path, b"short")
