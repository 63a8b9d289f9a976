"""Two visits' measurements side by side: :mod:`shared.records.comparison` (moved there so
the file server's ``GET /visits/{id}/compare`` and the physician's client compute the same)."""

from __future__ import annotations

from shared.records.comparison import (
    CURVE_POINTS,
    area_history,
    compare,
    distance_summary,
    latest_wound,
    visit_summary,
)

__all__ = [
    "CURVE_POINTS",
    "area_history",
    "compare",
    "distance_summary",
    "latest_wound",
    "visit_summary",
]
