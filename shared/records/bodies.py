"""Request bodies of records that more than one service accepts (pydantic, strict).

The admin service's routes and the file server's control channel validate measurements with
the same models, so a value refused over HTTP is refused over the control channel too.
"""

from __future__ import annotations

import re
from datetime import datetime
from typing import Annotated, Literal

from pydantic import (
    AfterValidator,
    AwareDatetime,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StringConstraints,
    model_validator,
)

from shared.db.base import check_instant

_RFC3339 = re.compile(r"^\d{4}-\d{2}-\d{2}[Tt ]\d{2}:\d{2}")


def _rfc3339_only(value: object) -> object:
    """Refuse numbers (pydantic would read them as Unix times): dates are RFC 3339 text."""
    if isinstance(value, str) and _RFC3339.match(value):
        return value
    if isinstance(value, datetime):
        return value
    raise ValueError("expected an RFC 3339 date-time with an offset, e.g. 2027-03-01T09:00:00Z")


#: A point in time: RFC 3339 with an offset (naive times and Unix numbers are refused), within
#: the range the records hold (:func:`shared.db.base.check_instant`: else a 422, not a 500).
Instant = Annotated[AwareDatetime, BeforeValidator(_rfc3339_only), AfterValidator(check_instant)]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


# --- measurements --------------------------------------------------------------------------

Millimetres = Annotated[float, Field(ge=0, le=10_000)]
Fraction = Annotated[float, Field(ge=0, le=1)]
TissueName = Literal["granulation", "slough", "necrosis", "other"]


class InfectedRegion(Strict):
    grade: Annotated[int, Field(ge=0, le=3)]
    area_mm2: Annotated[float, Field(ge=0, le=1e6)]
    mean_delta_a: Annotated[float, Field(ge=-256, le=256)]
    peak_delta_a: Annotated[float, Field(ge=-256, le=256)]
    reach_mm: Millimetres
    bbox: Annotated[
        list[Annotated[int, Field(ge=0, le=100_000)]], Field(min_length=4, max_length=4)
    ]
    area_3d_mm2: Annotated[float, Field(ge=0, le=1e6, description="on the skin surface")] | None = (
        None
    )
    volume_mm3: (
        Annotated[float, Field(ge=0, le=1e7, description="swelling above or crater below the skin")]
        | None
    ) = None
    height_mm: (
        Annotated[float, Field(ge=-100, le=100, description="peak elevation (+) or depth (-)")]
        | None
    ) = None
    colour_grade: Annotated[int, Field(ge=0, le=3, description="the colour-only grade")] | None = (
        None
    )


class WoundMeasurementCreate(Strict):
    """One visit's wound analysis (``telemed wound report``'s JSON maps onto it)."""

    measured_at: Instant
    area_mm2: Annotated[float, Field(ge=0, le=1e6, description="3-D skin area")]
    projected_area_mm2: Annotated[float, Field(ge=0, le=1e6)] | None = None
    length_mm: Millimetres | None = None
    width_mm: Millimetres | None = None
    perimeter_mm: Annotated[float, Field(ge=0, le=1e5)] | None = None
    redness: Annotated[float, Field(ge=-128, le=128, description="wound bed mean a*")] | None = None
    periwound_delta_a: Annotated[float, Field(ge=-256, le=256)] | None = None
    infection_grade: Annotated[int, Field(ge=0, le=3)] | None = None
    tissue_fractions: dict[TissueName, Fraction] | None = None
    infected_regions: Annotated[list[InfectedRegion], Field(max_length=200)] | None = None
    method: Annotated[str, StringConstraints(min_length=1, max_length=64)]


#: The distance estimators (:mod:`shared.vision.distance`).
Estimator = Literal["law-of-sines", "closest-approach", "least-squares"]


class DistanceCreate(Strict):
    """A laser distance with its tolerance interval (seed 3.3), millimetres."""

    measured_at: Instant
    distance_mm: Annotated[float, Field(gt=0, le=10_000)]
    interval_mm: Annotated[list[Millimetres], Field(min_length=2, max_length=2)] | None = None
    confidence: Fraction | None = None
    method: Annotated[str, StringConstraints(min_length=1, max_length=32)]
    per_camera_mm: Annotated[list[float], Field(max_length=16)] | None = None
    estimator: Estimator | None = None
    spread_mm: Annotated[float, Field(ge=0, le=10_000)] | None = None

    @model_validator(mode="after")
    def _interval_in_order(self) -> DistanceCreate:
        if self.interval_mm is not None and self.interval_mm[0] > self.interval_mm[1]:
            raise ValueError("interval_mm must be [low, high] with low <= high")
        if self.per_camera_mm is not None and not all(0 < v <= 10_000 for v in self.per_camera_mm):
            raise ValueError("per_camera_mm must be distances in (0, 10000] mm")
        return self


def region_rows(regions: list[InfectedRegion] | None) -> list[dict[str, object]] | None:
    """The infected regions as stored (JSON): fields not measured are left out."""
    if regions is None:
        return None
    return [r.model_dump(exclude_none=True) for r in regions]


SensorCode = Literal["heart-rate", "spo2", "body-temp"]
#: UCUM unit of each sensor code.
SENSOR_UNITS: dict[str, str] = {"heart-rate": "/min", "spo2": "%", "body-temp": "Cel"}


class SensorReadingCreate(Strict):
    """One patient-network reading (Bluetooth GATT), a value in the code's UCUM unit."""

    measured_at: Instant
    code: SensorCode
    value: Annotated[float, Field(ge=-100, le=1000)]
    unit: Annotated[str, StringConstraints(max_length=16)]
    source: Annotated[str, StringConstraints(max_length=64)] | None = None


class SensorBatch(Strict):
    readings: Annotated[list[SensorReadingCreate], Field(min_length=1, max_length=1000)]
