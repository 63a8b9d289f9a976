"""Byte ranges of stored segments (RFC 9110): the pure range rules at their edges, and
``GET /visits/{id}/streams/{s}/segments[/{sequence}]`` through the app (206, 416,
If-Range, the whole segment; damaged objects never served; access and audit)."""

from __future__ import annotations

import base64
import hashlib

import pytest
from sqlalchemy import select

from file_server.ranges import Unsatisfiable, select_range
from file_server.storage.local import LocalVolume
from shared.db import AuditEvent
from tests.file_server.test_records_api import (
    FIRST_INDEX,
    SPLIT,
    STREAM,
    Coded,
    Server,
    coded,
    server,
)

__all__ = ["coded", "server"]  # the stored visit's fixtures

TAG = '"abc"'


@pytest.mark.parametrize(
    ("header", "length", "want"),
    [
        (None, 10, None),
        ("bytes=0-0", 10, (0, 0)),
        ("bytes=0-9", 10, (0, 9)),
        ("bytes=0-99", 10, (0, 9)),  # clipped to the end
        ("bytes=9-", 10, (9, 9)),
        ("bytes=3-", 10, (3, 9)),
        ("bytes=-1", 10, (9, 9)),
        ("bytes=-10", 10, (0, 9)),
        ("bytes=-99", 10, (0, 9)),
        ("bytes= 2 - 4 ", 10, (2, 4)),
        ("BYTES=1-2", 10, (1, 2)),
        ("bytes=5-4", 10, None),  # invalid: ignored
        ("bytes=-", 10, None),
        ("bytes=a-b", 10, None),
        ("items=0-1", 10, None),  # another unit: ignored
        ("bytes=0-1,3-4", 10, None),  # several: answered whole
        ("bytes", 10, None),
    ],
)
def test_ranges(header: str | None, length: int, want: tuple[int, int] | None) -> None:
    assert select_range(header, length, TAG) == want


@pytest.mark.parametrize(("header", "length"), [("bytes=10-", 10), ("bytes=10-20", 10),
                                                ("bytes=-0", 10), ("bytes=0-0", 0),
                                                ("bytes=-1", 0)])  # fmt: skip
def test_unsatisfiable(header: str, length: int) -> None:
    with pytest.raises(Unsatisfiable):
        select_range(header, length, TAG)


def test_if_range() -> None:
    assert select_range("bytes=1-2", 10, TAG, if_range=TAG) == (1, 2)
    assert select_range("bytes=1-2", 10, TAG, if_range='"other"') is None
    assert select_range("bytes=1-2", 10, TAG, if_range=f"W/{TAG}") is None  # weak: never
    assert select_range("bytes=1-2", 10, TAG, if_range="Wed, 21 Oct 2026 07:28:00 GMT") is None


SQLITE = pytest.mark.parametrize("backend", ["sqlite"])


def _seg_url(s: Server, seq: int | str = "") -> str:
    tail = f"/{seq}" if seq != "" else ""
    return f"/visits/{s.world['v1']}/streams/{STREAM}/segments{tail}"


@SQLITE
async def test_segments_and_ranges(server: Server, coded: Coded) -> None:
    s = server
    r = await s.http.get(_seg_url(s), headers=s.h("doc1"))
    assert r.status_code == 200, r.text
    listed = r.json()["segments"]
    first = b"".join(coded.units[:SPLIT])
    second = b"".join(coded.units[SPLIT:])
    assert [(g["sequence"], g["units"], g["first_index"], g["last_index"], g["size_bytes"])
            for g in listed] == [(1, SPLIT, FIRST_INDEX, FIRST_INDEX + SPLIT - 1, len(first)),
                                 (2, len(coded.units) - SPLIT, FIRST_INDEX + SPLIT,
                                  FIRST_INDEX + len(coded.units) - 1, len(second))]  # fmt: skip
    assert listed[0]["sha256"] == hashlib.sha256(first).hexdigest()

    whole = await s.http.get(_seg_url(s, 1), headers=s.h("doc1"))
    assert whole.status_code == 200 and whole.content == first
    assert whole.headers["accept-ranges"] == "bytes"
    etag = whole.headers["etag"]
    assert etag == f'"{hashlib.sha256(first).hexdigest()}"'
    digest = base64.b64encode(hashlib.sha256(first).digest()).decode()
    assert whole.headers["repr-digest"] == f"sha-256=:{digest}:"
    assert whole.headers["x-first-index"] == str(FIRST_INDEX)
    n = len(first)
    for header, lo, hi in (("bytes=0-0", 0, 0), (f"bytes={n - 1}-", n - 1, n - 1),
                           ("bytes=-5", n - 5, n - 1), (f"bytes=10-{n * 9}", 10, n - 1),
                           ("bytes=0-", 0, n - 1)):  # fmt: skip
        r = await s.http.get(_seg_url(s, 1), headers={**s.h("doc1"), "Range": header})
        assert r.status_code == 206, header
        assert r.content == first[lo : hi + 1]
        assert r.headers["content-range"] == f"bytes {lo}-{hi}/{n}"
        assert int(r.headers["content-length"]) == hi - lo + 1
    # a resumed download: the rest, pieced together, is the segment
    head = await s.http.get(_seg_url(s, 2), headers={**s.h("doc1"), "Range": "bytes=0-99"})
    rest = await s.http.get(
        _seg_url(s, 2),
        headers={**s.h("doc1"), "Range": "bytes=100-", "If-Range": head.headers["etag"]},
    )
    assert head.status_code == rest.status_code == 206
    assert head.content + rest.content == second
    stale = await s.http.get(_seg_url(s, 2), headers={**s.h("doc1"), "Range": "bytes=100-",
                                                       "If-Range": '"stale"'})  # fmt: skip
    assert stale.status_code == 200 and stale.content == second
    for header in (f"bytes={n}-", f"bytes={n + 5}-{n + 9}", "bytes=-0"):
        r = await s.http.get(_seg_url(s, 1), headers={**s.h("doc1"), "Range": header})
        assert r.status_code == 416, header
        assert r.headers["content-range"] == f"bytes */{n}" and r.content == b""
    several = await s.http.get(_seg_url(s, 1), headers={**s.h("doc1"), "Range": "bytes=0-1,4-5"})
    assert several.status_code == 200 and several.content == first
    missing = await s.http.get(_seg_url(s, 9), headers=s.h("doc1"))
    assert missing.status_code == 404
    async with s.ctx.sessions() as db:
        rows = (await db.scalars(select(AuditEvent).where(AuditEvent.entity_type == "Media"))).all()
    ranges = [
        (e.detail or {}).get("range") for e in rows if (e.detail or {}).get("view") == "segment"
    ]
    assert "0-0" in ranges and "all" in ranges and "unsatisfiable" in ranges
    assert all(str(e.patient_id) == s.world["p1"] for e in rows)


@SQLITE
async def test_segment_refusals(server: Server) -> None:
    s = server
    for url in (_seg_url(s), _seg_url(s, 1)):
        assert (await s.http.get(url)).status_code == 401
        for who, status in (("doc2", 404), ("nurse2", 404), ("admin", 403), ("robot1", 403)):
            r = await s.http.get(url, headers={**s.h(who), "Range": "bytes=0-0"})
            assert r.status_code == status, (who, url, r.text)
    store = s.ctx.store
    assert isinstance(store, LocalVolume)
    path = store.objects / s.objects[0]
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    r = await s.http.get(_seg_url(s, 1), headers={**s.h("doc1"), "Range": "bytes=0-0"})
    assert r.status_code == 500 and r.json()["type"] == "urn:telemed:problem:integrity"
    assert (await s.http.get(_seg_url(s, 2), headers=s.h("doc1"))).status_code == 200
