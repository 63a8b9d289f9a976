"""The relay benchmark's arithmetic: what counts as a unit on time at a viewer."""

from __future__ import annotations

from typing import Any

from benchmarks.relay import viewer_figures


def _sub(
    viewer: int, stream: str, units: list[tuple[int, float]], skipped: int = 0
) -> dict[str, Any]:
    rows = [[i, lat, i % 10 == 0, lat / 2] for i, lat in units]  # index, latency, key, to relay
    return {"visit": "v", "viewer": viewer, "stream": stream, "skipped": skipped,
            "units": rows, "close": 1000}  # fmt: skip


def test_units_are_counted_from_the_join_and_missing_ones_are_late() -> None:
    captured = {"v": {"camera-1": list(range(100)), "camera-2": list(range(100))}}
    watched = {
        "wall_s": 10.0,
        "cpu_s": 1.0,
        "subscriptions": [
            # viewer 0 joins camera-1 at 20: 80 counted, one late (0.25 s), two never came
            _sub(
                0,
                "camera-1",
                [(i, 0.25 if i == 50 else 0.01) for i in range(20, 100) if i not in (60, 61)],
                skipped=2,
            ),  # fmt: skip
            _sub(0, "camera-2", [(i, 0.02) for i in range(10, 100)]),
            # viewer 1 never got camera-2: all 100 of it missed
            _sub(1, "camera-1", [(i, 0.02) for i in range(0, 100)]),
            _sub(1, "camera-2", []),
        ],
    }
    fig = viewer_figures(watched, captured)
    by = {v["viewer"]: v for v in fig["per_viewer"]}
    assert by[0]["counted"] == 80 + 90 and by[0]["received"] == 78 + 90
    assert by[0]["on_time"] == 77 + 90 and by[0]["skipped"] == 2
    assert by[1]["counted"] == 200 and by[1]["on_time"] == 100
    assert by[1]["on_time_share"] == 0.5
    assert fig["worst_viewer_share"] == 0.5
    assert fig["units_counted"] == 370 and fig["units_on_time"] == 267
    assert fig["viewer_process_cpu_cores"] == 0.1
    assert fig["latency_ms"]["max"] == 250.0
    assert fig["to_relay_ms"]["max"] == fig["relay_to_viewer_ms"]["max"] == 125.0
