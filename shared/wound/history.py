"""A patient's wound across visits: the series, each visit's changes, and the prediction.

Pure functions, shared by the records (``GET /patients/{id}/wound-progress`` and the
prediction stored with each wound measurement) and by the offline ``telemed wound report``
files, so both compute the same numbers from the same measurements.

Each visit contributes its **latest** wound measurement (a redrawn ROI's recomputation comes
last; of two measured at the same moment, the later in the order given, which for the
records is ``(measured_at, id)``, as :func:`shared.records.comparison.latest_wound`). For
every visit in time order:

- the values: wound area (mm^2, on the skin), infected area (the sum of the infected
  regions' areas, 3-D where measured, mm^2) and infected volume (the sum of the regions'
  volumes, mm^3; ``None`` when the measurement has no volumes), the infection grade;
- the change from the previous visit: absolute (this minus previous) and relative (% of the
  previous) for each value, the PAR (percent area reduction since the first visit), by the
  rules of :mod:`shared.wound.progress` (:func:`~shared.wound.progress.change`,
  :func:`~shared.wound.progress.par_pct`: the offline report's, the records' comparison's),
  and the verdict: ``improvement`` when the area fell by more than :data:`STABLE_PCT` %,
  ``regression`` when it grew by more than that, else ``stable`` (the 3-D area's p95 error
  on the simulated rig is ~2.6 %, so smaller changes are not told apart from noise);
- the healing prediction *as of that visit*: :func:`shared.wound.progress.progress` fitted to
  the visits up to and including it (``None`` before the second visit), so the prediction is
  "upgraded after each visit" and its history can be plotted.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import datetime
from typing import Any

from shared.wound.progress import ProgressError, change, par_pct, progress

#: A relative change of the wound area within +-STABLE_PCT % is ``stable``.
STABLE_PCT = 5.0
#: The prediction's interval probability.
CONFIDENCE = 0.9


@dataclass(frozen=True)
class VisitWound:
    """One visit's wound measurement, as the series reads it.

    Attributes
    ----------
    visit : str
        The visit (encounter) id.
    measured_at : datetime
        When it was measured (timezone-aware).
    area_mm2 : float
        Wound area on the skin, mm^2 (> 0).
    infected_area_mm2 : float or None
        Sum of the infected regions' areas, mm^2.
    infected_volume_mm3 : float or None
        Sum of the infected regions' volumes, mm^3 (``None``: not measured).
    infection_grade : int or None
        The visit's grade, 0-3.
    """

    visit: str
    measured_at: datetime
    area_mm2: float
    infected_area_mm2: float | None = None
    infected_volume_mm3: float | None = None
    infection_grade: int | None = None


def region_totals(regions: Iterable[Mapping[str, Any]] | None) -> tuple[float | None, float | None]:
    """(infected area mm^2, infected volume mm^3) of a measurement's ``infected_regions``.

    A region's 3-D area (``area_3d_mm2``) is used where present, else its ``area_mm2``; the
    volume is the sum of ``volume_mm3`` where every region has one, else ``None``. No regions
    (``None``) gives ``(None, None)``; an empty list ``(0.0, 0.0)``.
    """
    if regions is None:
        return None, None
    rows = list(regions)
    area = 0.0
    for r in rows:
        flat, curved = r.get("area_mm2"), r.get("area_3d_mm2")
        area += float(curved if curved is not None else flat or 0.0)
    volumes: list[float] = [float(r["volume_mm3"]) for r in rows if r.get("volume_mm3") is not None]
    return area, (sum(volumes) if len(volumes) == len(rows) else None)


def latest_per_visit(rows: Iterable[VisitWound]) -> list[VisitWound]:
    """Each visit's latest measurement (of two at the same moment, the later in ``rows``),
    the visits in time order (ties by visit id)."""
    best: dict[str, VisitWound] = {}
    for r in rows:
        if r.visit not in best or r.measured_at >= best[r.visit].measured_at:
            best[r.visit] = r
    return sorted(best.values(), key=lambda r: (r.measured_at, r.visit))


def verdict(change_pct: float) -> str:
    """``improvement``, ``regression`` or ``stable`` for a relative area change (%)."""
    if change_pct < -STABLE_PCT:
        return "improvement"
    if change_pct > STABLE_PCT:
        return "regression"
    return "stable"


def prediction(visits: Sequence[VisitWound]) -> dict[str, Any] | None:
    """The healing prediction from ``visits`` (time order, one per visit), or ``None``.

    Returns
    -------
    dict or None
        :meth:`shared.wound.progress.Progress.to_json` (PAR %, decay per day, healing day
        since the first visit with its :data:`CONFIDENCE` interval, the 4-week rule) plus
        ``visits`` (how many it used) and ``as_of`` (the last visit's measurement time,
        ISO 8601); an unbounded interval end is ``None`` (JSON has no infinity). ``None``
        with fewer than two visits or when no fit is possible (two visits measured at the
        same moment: the days must increase).
    """
    if len(visits) < 2:
        return None
    t0 = visits[0].measured_at
    days = [(v.measured_at - t0).total_seconds() / 86400.0 for v in visits]
    try:
        fit = progress(days, [v.area_mm2 for v in visits], confidence=CONFIDENCE)
    except ProgressError:
        return None
    body = fit.to_json()
    if fit.healing_interval_days is not None:  # JSON has no infinity: null, unbounded
        body["healing_interval_days"] = [
            x if math.isfinite(x) else None for x in fit.healing_interval_days
        ]
    return {**body, "visits": len(visits), "as_of": visits[-1].measured_at.isoformat()}


def series(rows: Iterable[VisitWound]) -> list[dict[str, Any]]:
    """The wound progress of one patient, one entry per visit (see the module docstring).

    Returns
    -------
    list of dict
        ``{"visit", "measured_at", "day", "area_mm2", "infected_area_mm2",
        "infected_volume_mm3", "infection_grade", "change", "prediction"}``; ``change`` is
        ``None`` for the first visit, else ``{"area_mm2": {"change", "change_pct"},
        "infected_area_mm2": {...}, "infected_volume_mm3": {...}, "par_pct", "verdict"}``
        (mm^2, mm^3, %); ``day`` counts days since the first visit.
    """
    visits = latest_per_visit(rows)
    out: list[dict[str, Any]] = []
    for i, v in enumerate(visits):
        changes = None
        if i > 0:
            before, first = visits[i - 1], visits[0]
            area = change(v.area_mm2, before.area_mm2)
            changes = {
                "area_mm2": area,
                "infected_area_mm2": change(v.infected_area_mm2, before.infected_area_mm2),
                "infected_volume_mm3": change(v.infected_volume_mm3, before.infected_volume_mm3),
                "par_pct": par_pct(v.area_mm2, first.area_mm2),
                "verdict": verdict(float(area["change_pct"] or 0.0)),
            }
        out.append(
            {
                "visit": v.visit,
                "measured_at": v.measured_at.isoformat(),
                "day": (v.measured_at - visits[0].measured_at).total_seconds() / 86400.0,
                "area_mm2": v.area_mm2,
                "infected_area_mm2": v.infected_area_mm2,
                "infected_volume_mm3": v.infected_volume_mm3,
                "infection_grade": v.infection_grade,
                "change": changes,
                "prediction": prediction(visits[: i + 1]),
            }
        )
    return out


def from_record(visit: str, body: Mapping[str, Any]) -> VisitWound:
    """A :class:`VisitWound` of a wound measurement's fields (a stored row's or the body
    :func:`shared.wound.records.measurement` makes of a report)."""
    at = body["measured_at"]
    when = at if isinstance(at, datetime) else datetime.fromisoformat(str(at))
    area, volume = region_totals(body.get("infected_regions"))
    grade = body.get("infection_grade")
    return VisitWound(
        visit=visit,
        measured_at=when,
        area_mm2=float(body["area_mm2"]),
        infected_area_mm2=area,
        infected_volume_mm3=volume,
        infection_grade=None if grade is None else int(grade),
    )
