"""The demo's report from what the physician's client reads: the JSON fields, the PAR and the
healing fit of two visits, the terminal table."""

from __future__ import annotations

import math

import pytest

from admin import demo_report


def _view(vid: str, day: int, area: float, grade: int, prev: str | None) -> dict:  # type: ignore[type-arg]
    at = f"2027-03-{1 + day:02d}T09:00:00Z"
    return {
        "visit": {"id": vid, "period_start": at, "status": "completed"},
        "distance": [
            {
                "measured_at": at,
                "distance_mm": d,
                "interval_mm": [d - 1, d + 1],
                "confidence": 0.99,
                "method": "calibrated",
            }
            for d in (599.0, 600.0, 601.5)
        ],  # fmt: skip
        "wound": [
            {
                "measured_at": at,
                "area_mm2": area,
                "infection_grade": grade,
                "periwound_delta_a": 9.0 if grade else 2.0,
            }
        ],  # fmt: skip
        "previous_visit": prev,
    }


def _manifest(n: int) -> dict:  # type: ignore[type-arg]
    cams = [{"stream": f"camera-{i}", "frames": [{"index": k} for k in range(n)]}
            for i in range(1, 5)]  # fmt: skip
    return {"streams": [*cams, {"stream": "audio", "frames": [{"index": 0}] * 300}]}


def test_report_json_and_text() -> None:
    views = [_view("v1", 0, 700.0, 2, None), _view("v2", 5, 560.0, 0, "v1")]
    results = [{"frames_captured": 360, "sim_truth": {"wound_area_mm2": 723.0,
                                                      "distance_mm": 600.4}}] * 2  # fmt: skip
    report = demo_report.build(views, [_manifest(90)] * 2, results, [0.0, 5.0], None)
    first, second = report["visits"]
    assert first["id"] == "v1" and first["started_at"] == "2027-03-01T09:00:00Z"
    assert first["distance_mm"] == 600.0 and first["interval_mm"] == [599.0, 601.0]
    assert first["frames_stored"] == 360 and first["frames_captured"] == 360
    assert first["true_area_mm2"] == 723.0 and second["infection_grade"] == 0
    assert report["par"] == pytest.approx(20.0)
    k = math.log(700 / 560) / 5
    assert report["predicted_healing_day"] == pytest.approx(math.log(700 / 5) / k)
    assert report["predicted_healing_interval_days"] is None  # two visits: no interval
    assert report["days"] == [0.0, 5.0]
    shown = demo_report.text(report)
    assert "visit 1 (day 0.0)" in shown and "visit 2 (day 5.0)" in shown
    assert "723 mm2 (-3.2 %)" in shown and "360 / 360" in shown
    assert "PAR 20.0 %" in shown and "the fit needs a third" in shown


def test_report_without_a_shrinking_wound() -> None:
    views = [_view("v1", 0, 500.0, 1, None), _view("v2", 5, 520.0, 1, "v1")]
    report = demo_report.build(views, [_manifest(3)] * 2, [{"frames_captured": 12}] * 2,
                               [0.0, 5.0], "http://127.0.0.1:1/")  # fmt: skip
    assert report["par"] < 0 and report["predicted_healing_day"] is None
    assert report["visits"][0]["true_area_mm2"] is None
    assert "no healing day predicted" in demo_report.text(report)
