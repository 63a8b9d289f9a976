"""``GET /visits/{id}/streams/{s}/frames?at=TIME``: the frame shown at a time (the latest
captured at or before it), and decoder states kept per stream (``DecoderCache``): frames
asked for in order go on from where the last request stopped, with the same pixels as a
decode from the key unit."""

from __future__ import annotations

from datetime import timedelta

import numpy as np
import pytest

from file_server.frames import DecoderCache, FrameCache
from tests.admin.world import T0
from tests.file_server.test_records_api import (
    FIRST_INDEX,
    STREAM,
    Coded,
    Server,
    _y4m,
    coded,
    server,
)

__all__ = ["coded", "server"]  # the stored visit's fixtures

pytestmark = pytest.mark.parametrize("backend", ["sqlite"])


def _url(s: Server) -> str:
    return f"/visits/{s.world['v1']}/streams/{STREAM}/frames"


async def test_frame_at_a_time(server: Server, coded: Coded) -> None:
    s = server
    # frame i was captured at T0 + i/30 s
    for offset_s, want in ((0.0, 0), (0.01, 0), (1 / 30, 1), (0.1, 3), (0.11, 3), (60.0, 4)):
        at = (T0 + timedelta(seconds=offset_s)).isoformat()
        r = await s.http.get(_url(s), params={"at": at, "format": "y4m"}, headers=s.h("doc1"))
        assert r.status_code == 200, (offset_s, r.text)
        assert r.headers["x-frame-index"] == str(FIRST_INDEX + want), offset_s
        _, planes = _y4m(r.content)
        assert all(np.array_equal(a, b) for a, b in zip(planes, coded.decoded[want], strict=True))
    png = await s.http.get(_url(s), params={"at": T0.isoformat()}, headers=s.h("nurse1"))
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    early = (T0 - timedelta(seconds=1)).isoformat()
    r = await s.http.get(_url(s), params={"at": early}, headers=s.h("doc1"))
    assert r.status_code == 404 and "at or before" in r.json()["detail"]
    r = await s.http.get(_url(s), params={"at": "yesterday"}, headers=s.h("doc1"))
    assert r.status_code == 422
    for who, status in (("doc2", 404), ("admin", 403), ("robot1", 403)):
        r = await s.http.get(_url(s), params={"at": T0.isoformat()}, headers=s.h(who))
        assert r.status_code == status, who


async def test_decoders_go_on_where_they_stopped(server: Server, coded: Coded) -> None:
    s = server
    decoders = DecoderCache(capacity=2)
    state = s.http._transport.app.state  # type: ignore[attr-defined]
    state.decoders, state.decoded_frames = decoders, FrameCache(capacity=0)  # decode each time
    order = [0, 1, 2, 4, 1, 3]  # forward (hits), then back (a fresh decoder), forward again
    for i in order:
        r = await s.http.get(f"{_url(s)}/{FIRST_INDEX + i}", params={"format": "y4m"},
                             headers=s.h("doc1"))  # fmt: skip
        assert r.status_code == 200, r.text
        _, planes = _y4m(r.content)
        assert all(np.array_equal(a, b) for a, b in zip(planes, coded.decoded[i], strict=True)), i
    # 0: miss; 1, 2, 4: go on; 1: behind, fresh; 3: goes on from 1
    assert (decoders.hits, decoders.misses) == (4, 2)
