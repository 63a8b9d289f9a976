"""Benchmark ``distance``: estimators and tolerance intervals, Monte Carlo on the simulated cross.

Each trial: the spot's true pixel in each of the four cameras, plus that camera's fixed bias
(a calibration residual) and Gaussian localisation noise; each camera's estimate is the beam
point nearest its ray; then every interval method. The ``calibrated`` method's error model
is fitted first from separate captures (400 per depth at 500, 750, ..., 1500 mm), as the
rig's calibration would.
"""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from scipy import stats

from shared.sim.cross import CrossRig
from shared.vision.calibration import pixel_ray
from shared.vision.distance import closest_approach
from shared.vision.rig import Rig
from shared.vision.tolerance import ErrorModel, tolerance_interval

METHODS = ("seed-gamma", "student-t", "calibrated")
LEVELS = (0.90, 0.95, 0.99)


def _estimates(rig: Rig, pixels: np.ndarray) -> np.ndarray:
    """(trials, 4) per-camera distances, mm, from (trials, 4, 2) spot pixels."""
    out = np.empty(pixels.shape[:2])
    for i, cam in enumerate(rig.cameras):
        for n in range(pixels.shape[0]):
            c, d = pixel_ray(
                cam.camera_matrix, cam.dist_coeffs, cam.rotation, cam.translation, pixels[n, i]
            )
            out[n, i] = closest_approach(c, d, rig.laser_direction, rig.laser_origin)
    return out


def run(*, trials: int, distances: list[float], noises: list[float], seed: int, out: Path) -> None:
    sim = CrossRig()
    rig = Rig.from_json(sim.rig_json())
    rng = np.random.default_rng(seed)
    t0 = time.perf_counter()
    results: list[dict[str, Any]] = []
    for noise in noises:
        depths = [500.0, 750.0, 1000.0, 1250.0, 1500.0]
        model = ErrorModel.fit(
            depths, np.stack([_estimates(rig, sim.spot_pixels(d, noise, rng, 400)) for d in depths])
        )
        for distance in distances:
            est = _estimates(rig, sim.spot_pixels(distance, noise, rng, trials))
            row: dict[str, Any] = {"distance_mm": distance, "noise_px": noise}
            mean_err = np.abs(est.mean(axis=1) - distance)
            cal = [tolerance_interval(e, 0.99, "calibrated", model) for e in est]
            cal_err = np.abs(np.array([c.estimate_mm for c in cal]) - distance)
            for name, err in (("mean", mean_err), ("calibrated", cal_err)):
                row[f"abs_error_{name}_mm"] = {
                    "median": float(np.median(err)),
                    "p95": float(np.percentile(err, 95)),
                    "max": float(err.max()),
                }
            for method in METHODS:
                for level in LEVELS:
                    ivs = [tolerance_interval(e, level, method, model) for e in est]
                    hits = np.mean([iv.low_mm <= distance <= iv.high_mm for iv in ivs])
                    width = np.median([iv.width_mm for iv in ivs])
                    row[f"{method}@{level:g}"] = {
                        "coverage": float(hits),
                        "median_width_mm": float(width),
                    }
            # The oracle knows the true spread of the combined estimate (measured here against
            # the truth) and pays nothing for estimating it.
            true_sd = float(np.std(np.array([c.estimate_mm for c in cal]) - distance))
            for level in LEVELS:
                oracle = 2 * stats.norm.ppf((1 + level) / 2) * true_sd
                row[f"oracle_width@{level:g}_mm"] = float(oracle)
            results.append(row)
    report = {
        "benchmark": "distance",
        "when": datetime.now(UTC).isoformat(timespec="seconds"),
        "setup": {
            "trials": trials,
            "distances_mm": distances,
            "noise_px": noises,
            "seed": seed,
            "rig": {"baseline_mm": sim.baseline_mm, "bias_px": sim.bias_px},
            "seconds": round(time.perf_counter() - t0, 1),
        },
        "results": results,
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2) + "\n")
    print(
        f"{'noise px':>8} {'dist mm':>8} {'med err':>8} {'p95 err':>8} "
        + " ".join(f"{m[:10] + '@99':>15}" for m in METHODS)
        + f" {'oracle w':>9}"
    )
    for r in results:
        cells = " ".join(
            f"{100 * r[f'{m}@0.99']['coverage']:6.2f}% {r[f'{m}@0.99']['median_width_mm']:5.2f}mm"
            for m in METHODS
        )
        print(
            f"{r['noise_px']:8.2f} {r['distance_mm']:8.0f} "
            f"{r['abs_error_calibrated_mm']['median']:8.3f} "
            f"{r['abs_error_calibrated_mm']['p95']:8.3f} {cells} "
            f"{r['oracle_width@0.99_mm']:7.2f}mm"
        )
    print(f"wrote {out}")
