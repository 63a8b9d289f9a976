"""The ``propagated`` interval (shared/vision/uncertainty.py) on the simulated cross."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import stats

from shared.sim.cross import DEFAULT_DIST, DEFAULT_K, CalibrationOffset, CrossRig, true_spot_pixels
from shared.vision.rig import Rig, rig_terms
from shared.vision.uncertainty import (
    DEFAULT_UNCERTAINTY,
    CalibrationUncertainty,
    CameraTerms,
    UncertaintyError,
    propagate,
)

STATED = CalibrationOffset(
    DEFAULT_UNCERTAINTY.focal_rel,
    DEFAULT_UNCERTAINTY.principal_point_px,
    DEFAULT_UNCERTAINTY.rotation_rad,
    DEFAULT_UNCERTAINTY.position_mm,
)


def simulate(n: int, noise: float, seed: int) -> tuple[Rig, np.ndarray, np.ndarray]:
    sim = CrossRig()
    rng = np.random.default_rng(seed)
    d = rng.uniform(600.0, 1400.0, n)
    px = true_spot_pixels(sim, d, STATED, rng) + noise * rng.standard_normal((n, 4, 2))
    return Rig.from_json(sim.rig_json()), d, px


def terms(rig: Rig, px: np.ndarray) -> list[CameraTerms]:
    return rig_terms(rig, px)


def test_the_simulated_cameras_project_as_opencv_does() -> None:
    sim = CrossRig()
    d = np.array([600.0, 1000.0, 1400.0])
    got = true_spot_pixels(sim, d, CalibrationOffset(), np.random.default_rng(0))
    for i, cam in enumerate(sim.cameras()):
        r, t = np.asarray(cam["R"]), np.asarray(cam["t"])
        want = cv2.projectPoints(
            d[:, None] * sim.beam[None],
            cv2.Rodrigues(r)[0],
            t,
            np.asarray(DEFAULT_K),
            np.asarray(DEFAULT_DIST),
        )[0].reshape(-1, 2)
        assert np.abs(got[:, i] - want).max() < 1e-9


def test_propagated_variances_match_the_errors() -> None:
    """Each camera's predicted variance (calibration + noise) is its error's variance."""
    noise = 0.25
    rig, d, px = simulate(4000, noise, seed=5)
    for t in terms(rig, px):
        predicted = np.mean(t.cal_var_mm2 + noise**2 * t.gain_mm2)
        assert np.mean((t.h_mm - d) ** 2) == pytest.approx(predicted, rel=0.1)
        assert np.mean(t.miss_mm**2) == pytest.approx(
            np.mean(t.miss_cal_var_mm2 + noise**2 * t.miss_gain_mm2), rel=0.1
        )


@pytest.mark.parametrize("noise", [0.1, 0.5])
def test_propagated_covers_and_beats_student_t(noise: float) -> None:
    rig, d, px = simulate(3000, noise, seed=int(10 * noise))
    p = propagate(terms(rig, px), 0.99)
    assert np.mean((p.low_mm <= d) & (d <= p.high_mm)) >= 0.985
    h = np.stack([t.h_mm for t in terms(rig, px)], axis=1)
    t_width = 2 * stats.t.ppf(0.995, 3) * h.std(axis=1, ddof=1) / 2
    assert np.median(p.high_mm - p.low_mm) < np.median(t_width)
    assert np.mean(~p.used.all(axis=1)) < 0.02  # good cameras are seldom rejected (~1 % at 0.5 px)


def test_a_bad_spot_is_rejected() -> None:
    rig, d, px = simulate(200, 0.1, seed=3)
    px[:, 2, 1] += 3.0  # camera c3's spot 3 px off across its baseline (x) and along it
    px[:, 2, 0] += 3.0
    p = propagate(terms(rig, px), 0.99)
    assert np.mean(~p.used[:, 2]) > 0.9
    clean = propagate(terms(rig, simulate(200, 0.1, seed=3)[2]), 0.99)
    assert np.median(np.abs(p.estimate_mm - d)) < 2 * np.median(np.abs(clean.estimate_mm - d))


def test_uncertainty_json() -> None:
    u = CalibrationUncertainty(rotation_rad=2e-4)
    assert CalibrationUncertainty.from_json(u.to_json()) == u
    for bad, message in (
        ({"focal": 1}, "unknown keys"),
        ({"focal_rel": "x"}, "must hold numbers"),
        ({"position_mm": -1}, "position_mm must be >= 0"),
        ({"spot_floor_px": 0}, "spot_floor_px must be > 0"),
        ([], "must be an object"),
    ):
        with pytest.raises(UncertaintyError, match=message):
            CalibrationUncertainty.from_json(bad)
    rig, _, px = simulate(5, 0.1, seed=1)
    with pytest.raises(UncertaintyError, match="confidence"):
        propagate(terms(rig, px), 1.5)
