"""Tolerance intervals: the seed's Gamma model as corrected, Student-t, and the calibrated default.

Coverage is measured by Monte Carlo with a seeded generator: four cameras at 1000 mm with
Gaussian errors (sigma 2 mm, camera biases up to 1.5 mm), 20,000 trials.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from shared.vision.tolerance import (
    ErrorModel,
    ToleranceError,
    calibrated,
    gamma_parameters,
    seed_gamma,
    student_t,
    tolerance_interval,
)

TRUE_MM = 1000.0
BIAS = np.array([1.5, -0.5, 0.8, -1.0])
SIGMA = np.array([2.0, 1.5, 2.5, 2.0])
TRIALS = 20_000


def captures(rng: np.random.Generator, n: int, distance: float = TRUE_MM) -> np.ndarray:
    return distance + BIAS + SIGMA * rng.standard_normal((n, 4))


@pytest.fixture(scope="module")
def model() -> ErrorModel:
    rng = np.random.default_rng(7)
    depths = [500.0, 1000.0, 1500.0]
    return ErrorModel.fit(depths, np.stack([captures(rng, 400, d) for d in depths]))


def coverage(method: str, model: ErrorModel | None, confidence: float) -> tuple[float, float]:
    rng = np.random.default_rng(2026)
    hits, widths = 0, []
    for row in captures(rng, TRIALS):
        iv = tolerance_interval(row, confidence, method, model)
        hits += iv.contains(TRUE_MM)
        widths.append(iv.width_mm)
    return hits / TRIALS, float(np.median(widths))


def test_moments_match_the_corrected_formulas() -> None:
    h = np.array([998.0, 1001.0, 1003.0, 1000.0])
    alpha, beta = gamma_parameters(h)
    hbar, s2 = h.mean(), h.var(ddof=1)
    assert beta == pytest.approx(s2 / hbar) and alpha == pytest.approx(hbar**2 / s2)
    assert alpha * beta == pytest.approx(hbar)  # eq. (26)
    assert alpha * beta**2 == pytest.approx(s2)  # eq. (27)


def test_seed_gamma_interval_has_probability_c_under_its_own_model() -> None:
    h = np.array([998.0, 1001.0, 1003.0, 1000.0])
    alpha, beta = gamma_parameters(h)
    mean_dist = stats.gamma(a=4 * alpha, scale=beta / 4)  # eq. (25), normalised as corrected
    for kind in ("equal-tailed", "shortest"):
        iv = seed_gamma(h, 0.99, kind=kind)
        assert mean_dist.cdf(iv.high_mm) - mean_dist.cdf(iv.low_mm) == pytest.approx(0.99, abs=1e-6)
    eq, short = seed_gamma(h, 0.99), seed_gamma(h, 0.99, kind="shortest")
    assert short.width_mm <= eq.width_mm + 1e-9
    assert eq.method == "seed-gamma" and short.method == "seed-gamma-shortest"


def test_student_t_formula() -> None:
    h = np.array([998.0, 1001.0, 1003.0, 1000.0])
    iv = student_t(h, 0.95)
    half = stats.t.ppf(0.975, 3) * h.std(ddof=1) / 2.0
    assert iv.low_mm == pytest.approx(h.mean() - half) and iv.high_mm == pytest.approx(
        h.mean() + half
    )


@pytest.mark.slow
def test_seed_gamma_undercovers_as_documented() -> None:
    cov, _ = coverage("seed-gamma", None, 0.99)
    assert 0.88 <= cov <= 0.95  # SEED-NOTES: about 91.8 % at nominal 99 %


@pytest.mark.slow
def test_student_t_covers_but_wide(model: ErrorModel) -> None:
    cov_t, width_t = coverage("student-t", None, 0.99)
    cov_c, width_c = coverage("calibrated", model, 0.99)
    # Camera biases add to the between-camera spread here, so t over-covers a little.
    assert cov_t >= 0.985
    assert 0.985 <= cov_c <= 0.995
    assert width_t > 1.8 * width_c
    oracle = 2 * stats.norm.ppf(0.995) / np.sqrt(np.sum(1 / SIGMA**2))
    assert width_c <= 1.05 * oracle


@pytest.mark.slow
@pytest.mark.parametrize("confidence", [0.90, 0.95])
def test_calibrated_coverage_at_other_levels(model: ErrorModel, confidence: float) -> None:
    cov, _ = coverage("calibrated", model, confidence)
    assert abs(cov - confidence) <= 0.01


def test_calibrated_removes_camera_bias(model: ErrorModel) -> None:
    rng = np.random.default_rng(11)
    errors = [calibrated(row, model).estimate_mm - TRUE_MM for row in captures(rng, 2000)]
    plain = [row.mean() - TRUE_MM for row in captures(np.random.default_rng(11), 2000)]
    assert abs(np.mean(errors)) < 0.1  # bias removed by the error model
    assert abs(np.mean(plain) - BIAS.mean()) < 0.1  # the plain mean keeps the 0.2 mm bias
    assert np.median(np.abs(errors)) < 1.0


def test_error_model_interpolates_and_round_trips(model: ErrorModel) -> None:
    bias, sigma = model.at(750.0)
    lo, hi = model.at(500.0), model.at(1000.0)
    assert np.allclose(bias, (lo[0] + hi[0]) / 2) and np.allclose(sigma, (lo[1] + hi[1]) / 2)
    assert ErrorModel.from_json(model.to_json()) == model


def test_default_method_depends_on_the_model(model: ErrorModel) -> None:
    h = [1001.0, 999.5, 1000.2, 1000.9]
    assert tolerance_interval(h).method == "student-t"
    assert tolerance_interval(h, model=model).method == "calibrated"


@pytest.mark.parametrize(
    "estimates, message",
    [
        ([1000.0], "at least 2"),
        ([1000.0, float("nan")], "finite"),
        ([1000.0, -3.0], "positive"),
        ([1000.0, 1000.0, 1000.0, 1000.0], "all equal"),
    ],
)
def test_bad_estimates_are_refused(estimates: list[float], message: str) -> None:
    with pytest.raises(ToleranceError, match=message):
        seed_gamma(estimates)


def test_bad_inputs_are_refused(model: ErrorModel) -> None:
    with pytest.raises(ToleranceError, match="confidence"):
        student_t([1.0, 2.0], 1.5)
    with pytest.raises(ToleranceError, match="4 cameras"):
        calibrated([1000.0, 1001.0], model)
    with pytest.raises(ToleranceError, match="unknown interval method"):
        tolerance_interval([1.0, 2.0], method="bayes")
    with pytest.raises(ToleranceError, match="needs the rig's error_model"):
        tolerance_interval([1.0, 2.0], method="calibrated")
    with pytest.raises(ToleranceError, match="malformed"):
        ErrorModel.from_json({"depths_mm": [1.0]})
    with pytest.raises(ToleranceError, match="sigma > 0"):
        ErrorModel(depths_mm=(1.0,), bias_mm=((0.0,),), sigma_mm=((0.0,),), captures=5)
