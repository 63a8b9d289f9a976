"""Two visits' measurements side by side, and a patient's wound area across visits.

Pure functions over the file server's visit JSON (``GET /visits/{id}``: ``visit``,
``distance`` [{``measured_at``, ``distance_mm``, ``interval_mm``, ``confidence``,
``method``}], ``wound`` [{``measured_at``, ``area_mm2``, ...}], ``previous_visit``):

- :func:`visit_summary`: one visit's distance (median of its laser measurements, with the
  median bounds of their tolerance intervals) and its latest wound measurement;
- :func:`compare`: the ``telemed physician compare`` JSON, both visits' measurements and
  the change from the previous to the current one;
- :func:`area_history`: one point per visit with a wound measurement (days since the first)
  and the healing fit of :func:`shared.wound.progress.progress` (exponential area decay,
  predicted healing day with its interval) with the fitted curve to draw.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Sequence
from datetime import datetime
from typing import Any

import numpy as np

from shared.wound.progress import HEALED_MM2, ProgressError, change, progress

#: Points of the fitted area curve handed to the viewer's plot.
CURVE_POINTS = 48


def _time(text: str) -> datetime:
    return datetime.fromisoformat(text.replace("Z", "+00:00"))


def distance_summary(distance: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The median laser distance of a visit and the median bounds of its intervals.

    Parameters
    ----------
    distance : sequence of dict
        The visit JSON's ``distance`` entries.

    Returns
    -------
    dict or None
        ``{"distance_mm", "interval_mm": [low, high], "confidence", "method", "count"}``
        (millimetres), or ``None`` without a measurement.
    """
    rows = [d for d in distance if isinstance(d.get("distance_mm"), int | float)]
    if not rows:
        return None
    lows = [float(d["interval_mm"][0]) for d in rows if d.get("interval_mm")]
    highs = [float(d["interval_mm"][1]) for d in rows if d.get("interval_mm")]
    return {
        "distance_mm": statistics.median(float(d["distance_mm"]) for d in rows),
        "interval_mm": [statistics.median(lows), statistics.median(highs)] if lows else None,
        "confidence": rows[-1].get("confidence"),
        "method": rows[-1].get("method"),
        "count": len(rows),
    }


def latest_wound(wound: Sequence[dict[str, Any]]) -> dict[str, Any] | None:
    """The visit's latest wound measurement (a redrawn ROI's recomputation comes last; of
    two measured at the same moment, the later in the records' order, as
    :func:`shared.wound.history.latest_per_visit` chooses)."""
    rows = [w for w in wound if isinstance(w.get("area_mm2"), int | float)]
    if not rows:
        return None
    return max(rows[::-1], key=lambda w: str(w.get("measured_at") or ""))


def visit_summary(view: dict[str, Any]) -> dict[str, Any]:
    """One visit's measurements from its visit JSON.

    Returns
    -------
    dict
        ``visit`` (id), ``period_start``, ``status``, ``distance`` (every measurement),
        ``distance_summary`` (:func:`distance_summary`), ``wound`` (every measurement),
        ``wound_latest`` (:func:`latest_wound`), ``previous_visit``.
    """
    visit = view.get("visit") or {}
    distance = list(view.get("distance") or [])
    wound = list(view.get("wound") or [])
    return {
        "visit": visit.get("id"),
        "period_start": visit.get("period_start"),
        "status": visit.get("status"),
        "distance": distance,
        "distance_summary": distance_summary(distance),
        "wound": wound,
        "wound_latest": latest_wound(wound),
        "previous_visit": view.get("previous_visit"),
    }


def compare(current: dict[str, Any], previous: dict[str, Any] | None) -> dict[str, Any]:
    """The ``telemed physician compare`` JSON of two visits.

    Parameters
    ----------
    current, previous : dict
        The visits' JSON (``previous`` ``None``: the current visit has no earlier one).

    Returns
    -------
    dict
        ``{"current": summary, "previous": summary or null, "change": {"area_mm2":
        {"current", "previous", "change", "change_pct"}, "distance_mm": {...}}}`` (areas
        mm^2 of each visit's latest wound measurement, distances the visits' medians).
    """
    now = visit_summary(current)
    before = visit_summary(previous) if previous is not None else None

    def area(s: dict[str, Any] | None) -> float | None:
        w = s["wound_latest"] if s else None
        return float(w["area_mm2"]) if w else None

    def dist(s: dict[str, Any] | None) -> float | None:
        d = s["distance_summary"] if s else None
        return float(d["distance_mm"]) if d else None

    return {
        "current": now,
        "previous": before,
        "change": {
            "area_mm2": {
                "current": area(now),
                "previous": area(before),
                **change(area(now), area(before)),
            },
            "distance_mm": {
                "current": dist(now),
                "previous": dist(before),
                **change(dist(now), dist(before)),
            },
        },  # fmt: skip
    }


def area_history(visits: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A patient's wound area, one point per visit, with the healing fit.

    Parameters
    ----------
    visits : sequence of dict
        Visit JSONs of one patient, any order; those without a wound measurement give no
        point.

    Returns
    -------
    dict
        ``{"points": [{"visit", "measured_at", "day", "area_mm2"}], "fit": {...} or null,
        "fit_error": str or null}``: days since the first point, in time order; ``fit`` is
        :meth:`shared.wound.progress.Progress.to_json` plus ``curve`` ([day, mm^2] pairs of
        the fitted ``A0 exp(-k t)``) and ``healed_mm2``.
    """
    found: list[tuple[datetime, str, float]] = []
    for view in visits:
        w = latest_wound(list(view.get("wound") or []))
        visit_id = (view.get("visit") or {}).get("id")
        if w is None or not w.get("measured_at") or visit_id is None:
            continue
        found.append((_time(str(w["measured_at"])), str(visit_id), float(w["area_mm2"])))
    found.sort()
    if not found:
        return {"points": [], "fit": None, "fit_error": "no wound measurements"}
    t0 = found[0][0]
    days = [(at - t0).total_seconds() / 86400.0 for at, _, _ in found]
    areas = [a for _, _, a in found]
    points = [
        {"visit": vid, "measured_at": at.isoformat(), "day": day, "area_mm2": a}
        for (at, vid, a), day in zip(found, days, strict=True)
    ]
    try:
        result = progress(days, areas)
    except ProgressError as exc:
        return {"points": points, "fit": None, "fit_error": str(exc)}
    fit = result.to_json()
    slope, intercept = np.polyfit(np.asarray(days), np.log(np.asarray(areas)), 1)
    end = max(days[-1], result.healing_day or 0.0)
    end = min(end, days[-1] * 4 + 1.0)  # a slow fit is drawn a while past the last visit
    curve = [
        [float(t), float(math.exp(intercept + slope * t))]
        for t in np.linspace(0.0, end, CURVE_POINTS)
    ]
    return {"points": points, "fit": {**fit, "curve": curve, "healed_mm2": HEALED_MM2},
            "fit_error": None}  # fmt: skip
