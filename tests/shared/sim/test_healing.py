"""The simulated wound's healing (the demo's two visits): smaller by the model's decay, its
periwound skin red at first and fading, the truth exact; the default scene unchanged."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.sim.scene import (
    COLOURS,
    HEAL_DECAY_PER_DAY,
    HEAL_ERYTHEMA,
    HEAL_ERYTHEMA_DAYS,
    SKIN,
    Patient,
    Wound,
    healing,
)


def test_area_decays_and_redness_fades() -> None:
    first, later = healing(0.0), healing(5.0)
    assert first.area_mm2 == pytest.approx(Wound().area_mm2)
    assert later.area_mm2 == pytest.approx(first.area_mm2 * math.exp(-5 * HEAL_DECAY_PER_DAY))
    assert first.erythema == pytest.approx(HEAL_ERYTHEMA)
    assert later.erythema == pytest.approx(HEAL_ERYTHEMA * math.exp(-5 / HEAL_ERYTHEMA_DAYS))
    assert later.centre == first.centre and later.amplitudes == first.amplitudes
    with pytest.raises(ValueError, match="healing day"):
        healing(-1.0)


def _ring(wound: Wound, reach_mm: float, n: int = 720) -> tuple[np.ndarray, np.ndarray]:
    """Surface points ``reach_mm`` outside the boundary, all around."""
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = wound.boundary(a) + reach_mm
    return wound.centre[0] + r * np.cos(a), wound.centre[1] + r * np.sin(a)


def test_erythema_reddens_the_skin_near_the_edge_only() -> None:
    red = Patient(wound=healing(0.0))
    plain = Patient(wound=Wound())
    near = _ring(red.wound, 2.0)
    far = _ring(red.wound, 30.0)
    ratio = red.colour(*near)[:, 2] / red.colour(*near)[:, 1]  # R / G
    assert ratio.mean() > 1.3 * (plain.colour(*near)[:, 2] / plain.colour(*near)[:, 1]).mean()
    np.testing.assert_allclose(red.colour(*far), plain.colour(*far), rtol=1e-4)
    inside = (np.array([red.wound.centre[0]]), np.array([red.wound.centre[1]]))
    np.testing.assert_allclose(red.colour(*inside), plain.colour(*inside))
    assert Wound().erythema == 0.0  # the default scene has none
    assert np.all(np.asarray(COLOURS[SKIN]) > 0)


def test_edge_distance() -> None:
    w = Wound()
    u, v = _ring(w, 3.0)
    np.testing.assert_allclose(w.edge_distance(u, v), 3.0, atol=1e-9)
    assert w.edge_distance(np.array([w.centre[0]]), np.array([w.centre[1]]))[0] < 0
