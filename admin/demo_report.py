"""The demo's comparison report: what ``telemed demo`` prints and writes as JSON.

Pure functions over what the physician's client reads from the file server (the visits'
JSON, ``GET /visits/{id}``, and their manifests) and what the robot printed for each visit
(``telemed robot run --once``'s JSON, with the simulator's truth in ``sim_truth``). The
measurements are summarised exactly as the physician's CLI and viewer do it
(:mod:`physician_client.comparison`: the visit's median laser distance with the median
bounds of its intervals, its latest wound measurement, the area history with the healing
fit of :mod:`shared.wound.progress`). The ``trend`` is the second visit's area change
against the first's under the wound series' own rule (:func:`shared.wound.history.verdict`:
beyond +-5 % an improvement or a regression), its ``stable`` named ``unchanged`` here.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from physician_client.comparison import area_history, compare, visit_summary
from shared.wound.history import verdict

#: :func:`shared.wound.history.verdict`'s words as the report's ``trend``.
TRENDS = {"improvement": "improvement", "regression": "regression", "stable": "unchanged"}


def trend(area_change_pct: float | None) -> str | None:
    """``improvement``, ``regression`` or ``unchanged`` for the area's relative change (%)
    (the wound series' rule); None when either visit has no area."""
    return None if area_change_pct is None else TRENDS[verdict(area_change_pct)]


def camera_frames(manifest: dict[str, Any]) -> int:
    """Camera frames a manifest lists (``camera-1`` .. ``camera-4``; audio and sensors apart)."""
    return sum(
        len(s.get("frames") or [])
        for s in manifest.get("streams") or []
        if str(s.get("stream", "")).startswith("camera-")
    )


def build(
    views: Sequence[dict[str, Any]],
    manifests: Sequence[dict[str, Any]],
    robot_results: Sequence[dict[str, Any]],
    healing_days: Sequence[float],
    viewer_url: str | None,
) -> dict[str, Any]:
    """The report's JSON.

    Parameters
    ----------
    views : sequence of dict
        The visits' JSON from the file server, oldest first (two at least).
    manifests : sequence of dict
        Their manifests (the server's), in the same order.
    robot_results : sequence of dict
        What the robot printed for each visit (``frames_captured``, ``sim_truth``).
    healing_days : sequence of float
        The simulated wound's healing day at each visit.
    viewer_url : str or None
        The physician's viewer.

    Returns
    -------
    dict
        ``{"visits": [{"id", "started_at", "distance_mm", "interval_mm", "area_mm2",
        "true_area_mm2", "infection_grade", "frames_stored", "frames_captured", ...}],
        "trend", "par", "predicted_healing_day", ..., "viewer_url"}``: ``trend`` the
        verdict on the area's change (:func:`trend`: ``improvement``, ``regression`` or
        ``unchanged``; None without both areas), ``par`` the percent area
        reduction since the first visit, ``predicted_healing_day`` days after the first
        visit's wound measurement (the fit's origin), None where the fit gives none.
    """
    visits = []
    for view, manifest, result, day in zip(views, manifests, robot_results, healing_days,
                                           strict=True):  # fmt: skip
        s = visit_summary(view)
        d = s["distance_summary"] or {}
        w = s["wound_latest"] or {}
        truth = result.get("sim_truth") or {}
        visits.append({
            "id": s["visit"],
            "started_at": s["period_start"],
            "distance_mm": d.get("distance_mm"),
            "interval_mm": d.get("interval_mm"),
            "distance_count": d.get("count", 0),
            "true_distance_mm": truth.get("distance_mm"),
            "area_mm2": w.get("area_mm2"),
            "true_area_mm2": truth.get("wound_area_mm2"),
            "infection_grade": w.get("infection_grade"),
            "periwound_delta_a": w.get("periwound_delta_a"),
            "frames_stored": camera_frames(manifest),
            "frames_captured": result.get("frames_captured"),
            "healing_day": day,
        })  # fmt: skip
    history = area_history(views)
    fit = history["fit"] or {}
    change = compare(views[-1], views[-2])["change"]
    interval = fit.get("healing_interval_days")
    return {
        "visits": visits,
        "days": [p["day"] for p in history["points"]],
        "area_change_mm2": change["area_mm2"]["change"],
        "area_change_pct": change["area_mm2"]["change_pct"],
        "trend": trend(change["area_mm2"]["change_pct"]),
        "par": fit.get("par_pct"),
        "decay_per_day": fit.get("decay_per_day"),
        "predicted_healing_day": fit.get("healing_day"),
        "predicted_healing_interval_days": interval,
        "fit_error": history["fit_error"],
        "viewer_url": viewer_url,
    }


def _num(x: Any, fmt: str, unit: str = "") -> str:
    return "-" if not isinstance(x, int | float) else f"{x:{fmt}}{unit}"


def _pct(measured: Any, truth: Any) -> str:
    if not isinstance(measured, int | float) or not isinstance(truth, int | float) or not truth:
        return ""
    return f" ({100.0 * (measured - truth) / truth:+.1f} %)"


def text(report: dict[str, Any]) -> str:
    """The report as the terminal shows it (one visit per column)."""
    visits = report["visits"]
    days = report.get("days") or []
    head = ["", *(f"visit {i + 1} (day {days[i]:.1f})" if i < len(days) else f"visit {i + 1}"
                  for i in range(len(visits)))]  # fmt: skip

    def interval(v: dict[str, Any]) -> str:
        iv = v.get("interval_mm")
        return f"[{iv[0]:.1f}, {iv[1]:.1f}] mm" if iv else "-"

    rows = [
        head,
        ["started", *(str(v["started_at"])[:19].replace("T", " ") + " UTC" for v in visits)],
        ["distance (median)", *(_num(v["distance_mm"], ".1f", " mm") for v in visits)],
        ["  interval (median)", *(interval(v) for v in visits)],
        [
            "  simulator's truth",
            *(
                _num(v["true_distance_mm"], ".1f", " mm")
                + _delta(v["distance_mm"], v["true_distance_mm"])
                for v in visits
            ),
        ],  # fmt: skip
        ["wound area", *(_num(v["area_mm2"], ".0f", " mm2") for v in visits)],
        [
            "  simulator's truth",
            *(
                _num(v["true_area_mm2"], ".0f", " mm2") + _pct(v["area_mm2"], v["true_area_mm2"])
                for v in visits
            ),
        ],  # fmt: skip
        [
            "infection grade (0-3)",
            *(
                _num(v["infection_grade"], "d")
                + f" (periwound a* +{_num(v['periwound_delta_a'], '.1f')})"
                for v in visits
            ),
        ],  # fmt: skip
        [
            "frames stored/captured",
            *(f"{v['frames_stored']} / {v['frames_captured']}" for v in visits),
        ],  # fmt: skip
    ]
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  " + "   ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip()
             for r in rows]  # fmt: skip
    healing = report.get("predicted_healing_day")
    iv = report.get("predicted_healing_interval_days")
    if healing is None:
        why = report.get("fit_error") or "the area is not shrinking"
        when = f"no healing day predicted ({why})"
    else:
        span = (f"90 % interval [{iv[0]:.0f}, {_num(iv[1], '.0f')}]" if iv
                else "no interval from two visits: the fit needs a third")  # fmt: skip
        when = f"healed (< 5 mm2) predicted on day {healing:.0f} after visit 1 ({span})"
    lines.append(
        f"  change: area {_num(report.get('area_change_mm2'), '+.0f', ' mm2')}"
        f" ({_num(report.get('area_change_pct'), '+.1f', ' %')}): {report.get('trend') or '-'}, "
        f"PAR {_num(report.get('par'), '.1f', ' %')}; {when}"
    )
    return "\n".join(lines)


def _delta(measured: Any, truth: Any) -> str:
    if not isinstance(measured, int | float) or not isinstance(truth, int | float):
        return ""
    return f" ({measured - truth:+.1f} mm)"
