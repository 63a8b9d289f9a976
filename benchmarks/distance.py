"""Benchmark ``distance``: estimators and tolerance intervals, Monte Carlo on the simulated cross.

Three parts, every trial's intervals computed by each method (vectorised here; the first
trials are checked against :func:`shared.vision.tolerance.tolerance_interval` and
:func:`shared.vision.rig.measure_spots`):

``nominal``
    The spot's true pixel in each of the four cameras, plus that camera's fixed bias (a
    calibration residual, :attr:`CrossRig.bias_px`) and Gaussian localisation noise; each
    camera's estimate is the beam point nearest its ray. The ``calibrated`` method's error
    model is fitted first from separate captures (400 per depth at 500, 750, ..., 1500 mm),
    as the rig's calibration would.
``imperfect``
    Issue 18: every trial draws its own true cameras, off the RIG.json's nominal values by a
    focal scale, principal point, rotation and centre error
    (:func:`shared.sim.cross.true_spot_pixels`); the RIG.json keeps the nominal values and has
    no error model, so the default interval is ``propagated``. Distances uniform in
    600-1400 mm. ``stated``: the errors drawn from the uncertainty the method assumes
    (:data:`shared.vision.uncertainty.DEFAULT_UNCERTAINTY`: |pp| ~0.3 px, |rotation|
    ~1e-4 rad, |position| ~0.05 mm over their axes, focal 0.2 %); ``per-axis``: each axis at
    the full figure (pp 0.3 px in x and in y, ...), i.e. 1.4-1.7x worse than stated.
``misspecified``
    Issue 21: the nominal rig, distances uniform in 600-1400 mm, 0.25 px noise, but the
    errors are not what the intervals assume: Student-t (3 dof) spot noise of the same sd;
    errors correlated between cameras (a common component, correlation 0.5, along each
    camera's direction of increasing distance); the cameras' biases drifting after
    calibration (0.1 px per axis); one camera's spot off by 1.5 px (a bad spot).
``imperfect_with_error_model``
    The imperfect rigs again, each RIG.json now with its own error model fitted from 50 spot
    captures per depth (500-1500 mm) on that true rig, as ``rig-calibrate`` does: the
    ``calibrated`` interval.

Seeds: the reported run uses ``--seed`` (2026); the method's few settings (the outlier
threshold, a Bonferroni 0.1 %; the spot-noise floor, 0.03 px; the assumed calibration
uncertainty, issue 18's figures) were chosen a priori and checked during development on other
seeds (1 and 7), never fitted on the reported trials.
"""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy import stats

from shared.sim.cross import (
    CalibrationOffset,
    CrossRig,
    draw_cameras,
    project_spots,
    true_spot_pixels,
)
from shared.vision.calibration import pixel_rays
from shared.vision.rig import Rig, measure_spots, rig_terms
from shared.vision.tolerance import ErrorModel, tolerance_interval
from shared.vision.uncertainty import (
    DEFAULT_UNCERTAINTY,
    Propagated,
    beam_terms,
    propagate,
)

METHODS = ("seed-gamma", "student-t", "calibrated", "propagated")
LEVELS = (0.90, 0.95, 0.99)
Array = NDArray[np.float64]

#: Issue 18's calibration errors: ``stated`` = what the propagated interval assumes.
STATED = CalibrationOffset(
    DEFAULT_UNCERTAINTY.focal_rel,
    DEFAULT_UNCERTAINTY.principal_point_px,
    DEFAULT_UNCERTAINTY.rotation_rad,
    DEFAULT_UNCERTAINTY.position_mm,
)
PER_AXIS = CalibrationOffset(0.002, 0.3, 1e-4, 0.05)


def _estimates(rig: Rig, pixels: Array) -> Array:
    """(trials, 4) per-camera closest-approach distances, mm, from (trials, 4, 2) pixels."""
    out = np.empty(pixels.shape[:2])
    for i, cam in enumerate(rig.cameras):
        rays = pixel_rays(cam.camera_matrix, cam.dist_coeffs, cam.rotation, pixels[:, i])
        centre = -cam.rotation.T @ cam.translation
        out[:, i] = beam_terms(centre, rays, rig.laser_direction, rig.laser_origin)[0]
    return out


def _propagated(rig: Rig, pixels: Array, level: float) -> Propagated:
    return propagate(rig_terms(rig, pixels), level)


def _interval(method: str, est: Array, level: float, model: ErrorModel | None) -> Array:
    """(3, trials): centre, low, high of ``method`` (not ``propagated``) for every trial."""
    n = est.shape[1]
    mean = est.mean(axis=1)
    s2 = est.var(axis=1, ddof=1)
    if method == "student-t":
        half = stats.t.ppf((1 + level) / 2, n - 1) * np.sqrt(s2 / n)
        return np.stack([mean, mean - half, mean + half])
    if method == "seed-gamma":
        alpha, beta = mean * mean / s2, s2 / mean
        tail = (1 - level) / 2
        dist = stats.gamma(a=n * alpha, scale=beta / n)
        return np.stack([mean, dist.ppf(tail), dist.ppf(1 - tail)])
    if method == "calibrated":
        assert model is not None
        d, b, s = (np.asarray(x) for x in (model.depths_mm, model.bias_mm, model.sigma_mm))
        centre = mean
        for _ in range(2):
            bias = np.stack([np.interp(centre, d, b[:, i]) for i in range(n)], axis=1)
            sigma = np.stack([np.interp(centre, d, s[:, i]) for i in range(n)], axis=1)
            w = 1 / sigma**2
            centre = np.sum(w * (est - bias), axis=1) / np.sum(w, axis=1)
        half = stats.norm.ppf((1 + level) / 2) / np.sqrt(np.sum(w, axis=1))
        return np.stack([centre, centre - half, centre + half])
    raise ValueError(method)


def _per_rig_calibrated(
    est: Array, level: float, depths: Array, bias: Array, sigma: Array
) -> Array:
    """(3, N) ``calibrated`` intervals, each trial with its own error model.

    ``est`` (N, n) mm; ``bias``, ``sigma`` (N, D, n) mm at ``depths`` (D,) mm; as
    :func:`shared.vision.tolerance.calibrated` (linear in depth, nearest outside).
    """
    rows = np.arange(len(est))

    def at(table: Array, x: Array) -> Array:
        j = np.clip(np.searchsorted(depths, x) - 1, 0, len(depths) - 2)
        f = np.clip((x - depths[j]) / (depths[j + 1] - depths[j]), 0.0, 1.0)[:, None]
        return np.asarray(table[rows, j] * (1 - f) + table[rows, j + 1] * f, np.float64)

    centre = est.mean(axis=1)
    for _ in range(2):
        w = 1 / at(sigma, centre) ** 2
        centre = np.sum(w * (est - at(bias, centre)), axis=1) / np.sum(w, axis=1)
    half = stats.norm.ppf((1 + level) / 2) / np.sqrt(np.sum(w, axis=1))
    return np.stack([centre, centre - half, centre + half])


def _errors(err: Array) -> dict[str, float]:
    a = np.abs(err)
    return {"median": float(np.median(a)), "p95": float(np.percentile(a, 95)), "max": a.max()}


def _evaluate(
    rig: Rig,
    pixels: Array,
    truth: Array,
    model: ErrorModel | None,
    methods: tuple[str, ...] = METHODS,
) -> dict[str, Any]:
    """Errors of the estimates and each method's coverage / median width at each level."""
    est = _estimates(rig, pixels)
    row: dict[str, Any] = {"trials": int(len(truth))}
    row["abs_error_mean_mm"] = _errors(est.mean(axis=1) - truth)
    for method in methods:
        for level in LEVELS:
            if method == "propagated":
                p = _propagated(rig, pixels, level)
                centre, low, high = p.estimate_mm, p.low_mm, p.high_mm
                if level == LEVELS[-1]:
                    row["propagated_rejected_fraction"] = float(np.mean(~p.used.all(axis=1)))
                    row["propagated_remeasure_fraction"] = float(
                        np.mean(~p.used.all(axis=1) | (p.chi2_p < 0.001))
                    )
                    row["propagated_spot_sigma_px_median"] = float(np.median(p.spot_sigma_px))
            else:
                centre, low, high = _interval(method, est, level, model)
            row[f"{method}@{level:g}"] = {
                "coverage": float(np.mean((low <= truth) & (truth <= high))),
                "median_width_mm": float(np.median(high - low)),
            }
        if method in ("calibrated", "propagated"):
            row[f"abs_error_{method}_mm"] = _errors(centre - truth)
    return row


def _check(rig: Rig, pixels: Array, model: ErrorModel) -> None:
    """The vectorised intervals equal the library's on the first trials."""
    est = _estimates(rig, pixels[:5])
    for method in ("seed-gamma", "student-t", "calibrated"):
        got = _interval(method, est, 0.99, model)
        for k in range(5):
            iv = tolerance_interval(est[k], 0.99, method, model)
            want = (iv.estimate_mm, iv.low_mm, iv.high_mm)
            assert np.allclose(got[:, k], want, rtol=0, atol=1e-6), (method, got[:, k], want)
    p = _propagated(rig, pixels[:5], 0.99)
    for k in range(5):
        m = measure_spots(rig, [tuple(xy) for xy in pixels[k]], 0.99, "propagated")
        assert abs(m.interval_mm[0] - p.low_mm[k]) < 1e-6, (m.interval_mm, p.low_mm[k])


def _correlated_noise(
    sim: CrossRig, distances: Array, noise: float, rho: float, rng: np.random.Generator
) -> Array:
    """(N, 4, 2) spot noise, px: a common part (correlation ``rho`` between the cameras'
    distances) along each camera's image direction of increasing distance, the rest i.i.d."""
    ahead = true_spot_pixels(sim, distances + 1.0, CalibrationOffset(), rng)
    here = true_spot_pixels(sim, distances, CalibrationOffset(), rng)
    direction = ahead - here
    direction /= np.linalg.norm(direction, axis=2, keepdims=True)
    common = rng.standard_normal(len(distances))[:, None, None] * direction
    own = rng.standard_normal((len(distances), 4, 2))
    # Along that direction: variance rho + (1 - rho) = 1; across it: (1 - rho) (so sd <= noise).
    return np.asarray(noise * (np.sqrt(rho) * common + np.sqrt(1 - rho) * own), np.float64)


def run(*, trials: int, distances: list[float], noises: list[float], seed: int, out: Path) -> None:
    sim = CrossRig()
    rig = Rig.from_json(sim.rig_json())
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    depths = [500.0, 750.0, 1000.0, 1250.0, 1500.0]

    def fit(noise: float) -> ErrorModel:
        caps = [_estimates(rig, sim.spot_pixels(d, noise, rng, 400)) for d in depths]
        return ErrorModel.fit(depths, np.stack(caps))

    nominal: list[dict[str, Any]] = []
    for noise in noises:
        model = fit(noise)
        for distance in distances:
            pixels = sim.spot_pixels(distance, noise, rng, trials)
            if not nominal:
                _check(rig, pixels, model)
            truth = np.full(trials, distance)
            row = {
                "distance_mm": distance,
                "noise_px": noise,
                **_evaluate(rig, pixels, truth, model),
            }
            # The oracle knows the true spread of the calibrated estimate and pays nothing
            # for estimating it.
            centre = _interval("calibrated", _estimates(rig, pixels), 0.99, model)[0]
            true_sd = float(np.std(centre - distance))
            for level in LEVELS:
                row[f"oracle_width@{level:g}_mm"] = float(
                    2 * stats.norm.ppf((1 + level) / 2) * true_sd
                )
            nominal.append(row)

    imperfect: list[dict[str, Any]] = []
    for offset_name, offset in (("stated", STATED), ("per-axis", PER_AXIS)):
        for noise in (0.1, 0.25):
            d = rng.uniform(600.0, 1400.0, trials)
            pixels = true_spot_pixels(sim, d, offset, rng) + noise * rng.standard_normal(
                (trials, 4, 2)
            )
            row = _evaluate(rig, pixels, d, None, ("seed-gamma", "student-t", "propagated"))
            imperfect.append(
                {"calibration_error": offset_name, "noise_px": noise, "offset": vars(offset), **row}
            )

    noise = 0.25
    model = fit(noise)
    bias = np.asarray(sim.bias_px)
    misspecified: list[dict[str, Any]] = []
    for case in ("gaussian", "student-t-3", "correlated-0.5", "bias-drift-0.1px", "bad-spot-1.5px"):
        d = rng.uniform(600.0, 1400.0, trials)
        truth_px = true_spot_pixels(sim, d, CalibrationOffset(), rng) + bias[None]
        if case == "student-t-3":
            err = noise / np.sqrt(3.0) * rng.standard_t(3, (trials, 4, 2))
        elif case == "correlated-0.5":
            err = _correlated_noise(sim, d, noise, 0.5, rng)
        else:
            err = noise * rng.standard_normal((trials, 4, 2))
        if case == "bias-drift-0.1px":
            err = err + 0.1 * rng.standard_normal((trials, 4, 2))
        if case == "bad-spot-1.5px":
            cam = rng.integers(0, 4, trials)
            angle = rng.uniform(0, 2 * np.pi, trials)
            err[np.arange(trials), cam] += 1.5 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        row = _evaluate(rig, truth_px + err, d, model)
        misspecified.append({"case": case, "noise_px": noise, **row})

    # The same imperfect rigs, but each RIG.json carries its own error model, fitted from
    # spot captures at known depths on that (true) rig as `telemed vision rig-calibrate`
    # does: the calibration's systematic error is then measured, not assumed.
    with_model: list[dict[str, Any]] = []
    captures = 50
    for offset_name, offset in (("stated", STATED), ("per-axis", PER_AXIS)):
        for noise in (0.1, 0.25):
            cams = draw_cameras(sim, trials, offset, rng)
            bias = np.empty((trials, len(depths), 4))
            sigma = np.empty((trials, len(depths), 4))
            for j, depth in enumerate(depths):
                truth_px = project_spots(sim, cams, np.full(trials, depth))
                px = truth_px[:, None] + noise * rng.standard_normal((trials, captures, 4, 2))
                err = _estimates(rig, px.reshape(-1, 4, 2)).reshape(trials, captures, 4) - depth
                bias[:, j], sigma[:, j] = err.mean(axis=1), err.std(axis=1, ddof=1)
            d = rng.uniform(600.0, 1400.0, trials)
            pixels = project_spots(sim, cams, d) + noise * rng.standard_normal((trials, 4, 2))
            est = _estimates(rig, pixels)
            cell: dict[str, Any] = {
                "calibration_error": offset_name,
                "noise_px": noise,
                "captures_per_depth": captures,
                "trials": trials,
                "abs_error_mean_mm": _errors(est.mean(axis=1) - d),
            }
            for level in LEVELS:
                centre, low, high = _per_rig_calibrated(est, level, np.asarray(depths), bias, sigma)
                cell[f"calibrated@{level:g}"] = {
                    "coverage": float(np.mean((low <= d) & (d <= high))),
                    "median_width_mm": float(np.median(high - low)),
                }
            cell["abs_error_calibrated_mm"] = _errors(centre - d)
            with_model.append(cell)

    report = {
        "benchmark": "distance",
        "when": datetime.now(UTC).isoformat(timespec="seconds"),
        "setup": {
            "trials": trials,
            "distances_mm": distances,
            "noise_px": noises,
            "seed": seed,
            "rig": {"baseline_mm": sim.baseline_mm, "bias_px": sim.bias_px},
            "assumed_calibration_uncertainty": DEFAULT_UNCERTAINTY.to_json(),
            "imperfect_and_misspecified_distances_mm": "uniform 600-1400",
            "seconds": round(time.perf_counter() - t0, 1),
        },
        "results": nominal,
        "imperfect": imperfect,
        "misspecified": misspecified,
        "imperfect_with_error_model": with_model,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2, default=float) + "\n")
    _print(nominal, imperfect, misspecified)
    for r in with_model:
        print(
            f"with error model {r['calibration_error']:>9} {r['noise_px']:5.2f} "
            f"{r['abs_error_mean_mm']['median']:6.3f} "
            f"{r['abs_error_calibrated_mm']['median']:6.3f} "
            f"{_cells(r, ('calibrated',))}"
        )
    print(f"wrote {out}")


def _cells(r: dict[str, Any], methods: tuple[str, ...]) -> str:
    return " ".join(
        f"{100 * r[f'{m}@0.99']['coverage']:6.2f}% {r[f'{m}@0.99']['median_width_mm']:6.2f}mm"
        for m in methods
    )


def _print(
    nominal: list[dict[str, Any]], imperfect: list[dict[str, Any]], misspec: list[dict[str, Any]]
) -> None:
    head = " ".join(f"{m[:10] + '@99':>16}" for m in METHODS)
    print(f"{'noise px':>8} {'dist mm':>8} {'med err':>8} {'p95 err':>8} {head} {'oracle w':>9}")
    for r in nominal:
        print(
            f"{r['noise_px']:8.2f} {r['distance_mm']:8.0f} "
            f"{r['abs_error_calibrated_mm']['median']:8.3f} "
            f"{r['abs_error_calibrated_mm']['p95']:8.3f} {_cells(r, METHODS)} "
            f"{r['oracle_width@0.99_mm']:7.2f}mm"
        )
    three = ("seed-gamma", "student-t", "propagated")
    print("\nimperfect calibration, 600-1400 mm: med err mean / propagated; coverage@99, width")
    for r in imperfect:
        print(
            f"{r['calibration_error']:>9} {r['noise_px']:5.2f} "
            f"{r['abs_error_mean_mm']['median']:6.3f} {r['abs_error_propagated_mm']['median']:6.3f}"
            f" {_cells(r, three)} rejected {100 * r['propagated_rejected_fraction']:.2f}%"
        )
    print("\nmisspecified noise, 0.25 px, 600-1400 mm: coverage@99, width")
    for r in misspec:
        print(f"{r['case']:>17} {_cells(r, METHODS)}")
