"""Healing progress across visits: area changes, percent area reduction, and the predicted
healing date from an exponential area decay fitted to the visit history.

Model: ``A(t) = A0 exp(-k t)`` (wound area shrinking in proportion to itself, the usual
first-order description of a healing wound's area), fitted by least squares on ``log A``
against the day of each visit. The wound counts as healed when the fitted area falls below
``healed_mm2``; the predicted healing day is ``log(A0_fit / healed) / k``, and its interval
comes from the Student-t interval of ``k`` (n - 2 degrees of freedom). Fewer than three
visits give a point estimate without an interval; a wound that is not shrinking gives no
date.

The clinical rule of thumb reported beside it: a diabetic foot ulcer whose area has not
fallen by at least 50 % after 4 weeks is unlikely to heal within 12 weeks (Sheehan et al.,
Diabetes Care 26:1879, 2003) - flagged ``par_4_weeks_ok`` once a visit at 4 weeks or later
exists (the area at day 28 interpolated on the fitted curve).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import stats

from shared.errors import InputError

HEALED_MM2 = 5.0
FOUR_WEEKS_DAYS = 28.0


class ProgressError(InputError):
    """Visit data that cannot be analysed (the message says why)."""


@dataclass(frozen=True)
class Progress:
    """The trend after the latest visit (days since the first visit; areas mm^2)."""

    change_mm2: float  # latest minus previous visit
    change_pct: float  # relative to the previous visit
    par_pct: float  # percent area reduction since the first visit
    decay_per_day: float | None
    healing_day: float | None
    healing_interval_days: tuple[float, float] | None
    par_4_weeks_ok: bool | None

    def to_json(self) -> dict[str, object]:
        return {
            "change_mm2": self.change_mm2,
            "change_pct": self.change_pct,
            "par_pct": self.par_pct,
            "decay_per_day": self.decay_per_day,
            "healing_day": self.healing_day,
            "healing_interval_days": (
                list(self.healing_interval_days) if self.healing_interval_days else None
            ),
            "par_4_weeks_ok": self.par_4_weeks_ok,
        }


def change(now: float | None, before: float | None) -> dict[str, float | None]:
    """The change from ``before`` to ``now``: ``{"change": now - before, "change_pct": % of
    before}`` (``None`` where a value is missing; ``change_pct`` ``None`` when ``before`` is 0).

    The one rule for every visit-to-visit change (wound area in :func:`progress`, the
    records' comparison and wound progress, infected area and volume, distance).
    """
    if now is None or before is None:
        return {"change": None, "change_pct": None}
    pct = 100.0 * (now - before) / before if before else None
    return {"change": now - before, "change_pct": pct}


def par_pct(area_mm2: float, first_mm2: float) -> float:
    """Percent area reduction since the first visit (positive: smaller)."""
    return 100.0 * (1.0 - area_mm2 / first_mm2)


def progress(
    days: Sequence[float],
    areas_mm2: Sequence[float],
    confidence: float = 0.9,
    healed_mm2: float = HEALED_MM2,
) -> Progress:
    """Analyse a visit history (days since the first visit, increasing; areas > 0)."""
    t = np.asarray(days, np.float64)
    a = np.asarray(areas_mm2, np.float64)
    if t.ndim != 1 or t.shape != a.shape or len(t) < 2:
        raise ProgressError("need at least two visits, each with a day and an area")
    if not np.all(np.isfinite(t)) or not np.all(np.isfinite(a)) or np.any(a <= 0):
        raise ProgressError("visit days and areas must be finite, areas positive")
    if np.any(np.diff(t) <= 0):
        raise ProgressError("visit days must increase")
    if not 0 < confidence < 1:
        raise ProgressError("confidence must be between 0 and 1")
    delta = change(float(a[-1]), float(a[-2]))
    fit = stats.linregress(t, np.log(a))
    k = float(-fit.slope)
    log_a0 = float(fit.intercept)
    healing_day = interval = None
    if k > 0:
        healing_day = max(0.0, (log_a0 - np.log(healed_mm2)) / k)
        if len(t) >= 3 and np.isfinite(fit.stderr) and fit.stderr > 0:
            q = stats.t.ppf(0.5 + confidence / 2, len(t) - 2)
            k_lo, k_hi = k - q * fit.stderr, k + q * fit.stderr
            far = float("inf") if k_lo <= 0 else (log_a0 - np.log(healed_mm2)) / k_lo
            interval = (max(0.0, (log_a0 - np.log(healed_mm2)) / k_hi), far)
    par_ok = None
    if t[-1] - t[0] >= FOUR_WEEKS_DAYS:
        at_4w = np.exp(log_a0 - k * (t[0] + FOUR_WEEKS_DAYS))
        par_ok = bool(1 - at_4w / a[0] >= 0.5)
    return Progress(
        change_mm2=float(delta["change"] or 0.0),
        change_pct=float(delta["change_pct"] or 0.0),
        par_pct=par_pct(float(a[-1]), float(a[0])),
        decay_per_day=k,
        healing_day=healing_day,
        healing_interval_days=interval,
        par_4_weeks_ok=par_ok,
    )
