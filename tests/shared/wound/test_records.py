"""A visit report with regions measured in 3-D maps onto a valid wound-measurement record
(the robot sends it so; the server refused such a report before the mapping)."""

from __future__ import annotations

from datetime import UTC, datetime

from shared.records.bodies import WoundMeasurementCreate
from shared.wound import colour
from shared.wound.records import measurement
from shared.wound.volume import RegionGeometry


def _report(regions: list[dict[str, object]]) -> dict[str, object]:
    return {
        "area_mm2": 600.0,
        "redness": {"delta_a": 9.0, "grade": 2, "wound_bed_a": 20.0},
        "tissue_fractions": {"granulation": 0.7, "slough": 0.2, "necrosis": 0.0, "other": 0.1},
        "infected_regions": regions,
    }


def test_regions_measured_in_3d_are_stored_with_volume_height_and_colour_grade() -> None:
    flat = colour.InfectedRegion(1, 118.0, 9.5, 14.0, 3.0, (10, 20, 30, 40))
    crater = RegionGeometry(flat, 121.5, 38.2, -0.9, -1.6, "sunken", 2, 1, 2,
                            "colour+volume", 400, 0.05)  # fmt: skip
    body = measurement(
        _report([crater.to_json(), flat.to_json()]), datetime(2026, 12, 23, tzinfo=UTC)
    )
    record = WoundMeasurementCreate.model_validate(body)
    assert record.infected_regions is not None
    measured, colour_only = record.infected_regions
    assert (measured.volume_mm3, measured.area_3d_mm2) == (38.2, 121.5)
    assert (measured.height_mm, measured.colour_grade, measured.grade) == (-1.6, 1, 2)
    assert colour_only.volume_mm3 is None and colour_only.grade == 1
