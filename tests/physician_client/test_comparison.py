"""Pure parts of the physician client: two visits compared, the area history with its
healing fit, the viewer's compact manifest and its in-memory frame cache."""

from __future__ import annotations

import asyncio
import math

import pytest

from physician_client.comparison import area_history, compare, distance_summary
from physician_client.viewer.media import CachedFrame, FrameCache, compact_manifest


def _visit(vid: str, day: int, area: float | None, distances: list[float]) -> dict[str, object]:
    date = f"2027-03-{1 + day:02d}"
    return {
        "visit": {"id": vid, "period_start": f"{date}T09:00:00Z", "status": "completed"},
        "distance": [
            {"measured_at": f"{date}T09:00:0{i}Z", "distance_mm": d,
             "interval_mm": [d - 1, d + 1], "confidence": 0.99, "method": "calibrated"}
            for i, d in enumerate(distances)
        ],
        "wound": [] if area is None else [
            {"id": f"w-{vid}-old", "measured_at": f"{date}T09:01:00Z", "area_mm2": 999.0},
            {"id": f"w-{vid}", "measured_at": f"{date}T09:02:00Z", "area_mm2": area},
        ],
        "previous_visit": None,
    }  # fmt: skip


def test_compare_two_visits() -> None:
    now, before = _visit("b", 14, 300.0, [600.0, 602.0, 601.0]), _visit("a", 0, 400.0, [598.0])
    got = compare(now, before)
    assert got["current"]["visit"] == "b" and got["previous"]["visit"] == "a"
    assert got["current"]["distance_summary"] == {
        "distance_mm": 601.0, "interval_mm": [600.0, 602.0], "confidence": 0.99,
        "method": "calibrated", "count": 3,
    }  # fmt: skip
    assert got["current"]["wound_latest"]["area_mm2"] == 300.0  # the latest, not the first
    area = got["change"]["area_mm2"]
    assert area == {"current": 300.0, "previous": 400.0, "change": -100.0, "change_pct": -25.0}
    assert got["change"]["distance_mm"]["change"] == pytest.approx(3.0)
    alone = compare(_visit("c", 0, None, []), None)
    assert alone["previous"] is None and alone["current"]["distance_summary"] is None
    assert alone["change"]["area_mm2"]["change"] is None
    assert distance_summary([]) is None


def test_area_history_and_healing_fit() -> None:
    areas = [400.0 * math.exp(-0.05 * d) for d in (0, 14, 28)]
    visits = [_visit(v, d, a, []) for v, d, a in zip("xyz", (0, 14, 28), areas, strict=True)]
    visits.append(_visit("none", 30, None, []))  # no measurement: no point
    got = area_history(list(reversed(visits)))
    assert [p["visit"] for p in got["points"]] == ["x", "y", "z"]
    assert [round(p["day"], 6) for p in got["points"]] == [0.0, 14.0, 28.0]
    fit = got["fit"]
    assert fit["decay_per_day"] == pytest.approx(0.05, rel=1e-6)
    assert fit["healing_day"] == pytest.approx(math.log(400 / 5) / 0.05, rel=1e-6)
    assert fit["curve"][0] == pytest.approx([0.0, 400.0], rel=1e-6)
    one = area_history(visits[:1])
    assert len(one["points"]) == 1 and one["fit"] is None and "two visits" in one["fit_error"]
    assert area_history([])["points"] == []


def test_compact_manifest() -> None:
    manifest = {
        "visit": "v",
        "streams": [
            {"stream": "camera-2", "frames": [
                {"index": 5, "captured_at": "2027-03-01T09:00:01.5Z", "key": False, "sha256": "b"},
                {"index": 4, "captured_at": "2027-03-01T09:00:01Z", "key": True, "sha256": "a"}]},
            {"stream": "audio", "frames": [{"index": 0, "captured_at": "2027-03-01T09:00:00Z"}]},
            {"stream": "camera-1", "frames": [
                {"index": 0, "captured_at": "2027-03-01T09:00:00.5Z", "key": True, "sha256": "c"}]},
        ],
    }  # fmt: skip
    got = compact_manifest(manifest)
    assert list(got["streams"]) == ["camera-1", "camera-2"]
    assert got["streams"]["camera-2"] == {"index": [4, 5], "t": [0.5, 1.0], "key": [True, False]}
    assert got["streams"]["camera-1"]["t"] == [0.0]


async def test_frame_cache_bounds_and_shares_fetches() -> None:
    cache = FrameCache(max_bytes=10)
    calls: list[str] = []

    def fetcher(key: str, size: int) -> object:
        async def fetch() -> CachedFrame:
            calls.append(key)
            await asyncio.sleep(0.01)
            return CachedFrame(b"x" * size, False, None)

        return fetch

    a, b = await asyncio.gather(cache.get("a", fetcher("a", 4)), cache.get("a", fetcher("a", 4)))
    assert a is b and calls == ["a"]  # one fetch for two waiters
    await cache.get("b", fetcher("b", 4))
    await cache.get("a", fetcher("a", 4))  # held: no fetch, now the most recent
    await cache.get("c", fetcher("c", 4))  # 12 bytes > 10: the least recent ("b") goes
    assert calls == ["a", "b", "c"] and cache.bytes == 8 and len(cache) == 2
    await cache.get("b", fetcher("b", 4))
    assert calls[-1] == "b"

    async def broken() -> CachedFrame:
        raise RuntimeError("down")

    with pytest.raises(RuntimeError):
        await cache.get("d", broken)
    assert len(cache) == 2
