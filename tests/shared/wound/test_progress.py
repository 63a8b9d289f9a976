"""Healing progress: changes and PAR exact, the decay fit recovers a known rate and healing
day, its interval covers the truth at about its level, the 4-week rule, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from shared.wound.progress import ProgressError, progress


def test_changes_and_par() -> None:
    p = progress([0, 7, 14], [400.0, 300.0, 240.0])
    assert p.change_mm2 == -60.0 and p.change_pct == pytest.approx(-20.0)
    assert p.par_pct == pytest.approx(40.0)


def test_exact_decay_gives_the_healing_day() -> None:
    k, a0 = 0.05, 500.0
    days = np.array([0.0, 7, 14, 21])
    p = progress(days, a0 * np.exp(-k * days), healed_mm2=5.0)
    assert p.decay_per_day == pytest.approx(k)
    assert p.healing_day == pytest.approx(np.log(a0 / 5.0) / k)
    assert p.par_4_weeks_ok is None  # no visit at 4 weeks yet


def test_interval_coverage_on_noisy_series() -> None:
    rng = np.random.default_rng(3)
    k, a0, level, hits, trials = 0.04, 600.0, 0.9, 0, 400
    truth = np.log(a0 / 5.0) / k
    days = np.array([0.0, 7, 14, 21, 28, 35])
    for _ in range(trials):
        areas = a0 * np.exp(-k * days) * np.exp(rng.normal(0, 0.08, len(days)))
        lo, hi = progress(days, areas, confidence=level).healing_interval_days  # type: ignore[misc]
        hits += lo <= truth <= hi
    assert 0.85 <= hits / trials <= 0.95


def test_four_week_rule_and_a_stalled_wound() -> None:
    fast = progress([0, 14, 28], [400.0, 260.0, 150.0])
    assert fast.par_4_weeks_ok is True
    slow = progress([0, 14, 28], [400.0, 370.0, 330.0])
    assert slow.par_4_weeks_ok is False
    stalled = progress([0, 7, 14], [300.0, 310.0, 320.0])
    assert stalled.healing_day is None and stalled.healing_interval_days is None


@pytest.mark.parametrize(
    ("days", "areas", "message"),
    [
        ([0], [10.0], "at least two"),
        ([0, 0], [10.0, 9.0], "increase"),
        ([0, 7], [10.0, -1.0], "positive"),
        ([0, 7], [10.0, float("nan")], "finite"),
    ],
)
def test_bad_input(days: list[float], areas: list[float], message: str) -> None:
    with pytest.raises(ProgressError, match=message):
        progress(days, areas)
