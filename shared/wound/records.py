"""A visit report (``analyse``'s JSON) as the records' wound measurement.

The file server's records API (today: the admin service's
``POST /visits/{id}/wound-measurements``) stores what :func:`measurement` returns; the
fields are those of :class:`shared.db.WoundMeasurement`.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

from shared.errors import InputError

METHOD = "telemed-wound/1 (U-Net mask, 4-view 3-D area, CIELAB)"


def measurement(
    report: dict[str, Any], measured_at: datetime, method: str = METHOD
) -> dict[str, Any]:
    """The record body of one report.

    Parameters
    ----------
    report : dict
        ``shared.wound.report.analyse`` output (as written by ``telemed wound report``).
    measured_at : datetime
        When the views were taken (timezone-aware).

    Raises
    ------
    InputError
        When the report lacks the fields a measurement needs.
    """
    if measured_at.tzinfo is None:
        raise InputError("measured_at must carry a time zone")
    try:
        redness = report["redness"]
        body = {
            "measured_at": measured_at.isoformat(),
            "area_mm2": float(report["area_mm2"]),
            "projected_area_mm2": _opt(report.get("projected_area_mm2")),
            "length_mm": _opt(report.get("length_mm")),
            "width_mm": _opt(report.get("width_mm")),
            "perimeter_mm": _opt(report.get("perimeter_mm")),
            "redness": _opt(redness.get("wound_bed_a")),
            "periwound_delta_a": _opt(redness.get("delta_a")),
            "infection_grade": int(redness["grade"]),
            "tissue_fractions": {k: float(v) for k, v in report["tissue_fractions"].items()},
            "infected_regions": _regions(report.get("infected_regions")),
            "method": method,
        }
    except (KeyError, TypeError, ValueError, AttributeError) as exc:
        raise InputError(f"not a wound report: {type(exc).__name__} {exc}") from None
    return body


#: The report's region keys that a stored region keeps, under the record's names
#: (:class:`shared.records.bodies.InfectedRegion`); the rest (matching diagnostics) stay in
#: the report.
_REGION_FIELDS = {
    "grade": "grade", "area_mm2": "area_mm2", "mean_delta_a": "mean_delta_a",
    "peak_delta_a": "peak_delta_a", "reach_mm": "reach_mm", "bbox": "bbox",
    "area_3d_mm2": "area_3d_mm2", "volume_mm3": "volume_mm3",
    "peak_elevation_mm": "height_mm", "grade_colour": "colour_grade",
}  # fmt: skip


def _regions(regions: Any) -> list[dict[str, Any]] | None:
    """The report's infected regions as the records API takes them."""
    if regions is None:
        return None
    return [
        {name: region[key] for key, name in _REGION_FIELDS.items() if region.get(key) is not None}
        for region in regions
    ]


def _opt(value: Any) -> float | None:
    return None if value is None else float(value)
