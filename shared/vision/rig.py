"""The camera rig (RIG.json) and the distance measurement it makes (``telemed vision measure``).

RIG.json, millimetres, rig frame centred on the laser::

    {"units": "mm",
     "laser": {"origin": [x, y, z], "direction": [x, y, z]},
     "cameras": [{"name": str, "camera_matrix": 3x3, "dist_coeffs": [k1, k2, p1, p2, k3],
                  "R": 3x3, "t": [3], "image_size": [w, h]}, ...],
     "error_model": {...},            # optional, see shared.vision.tolerance.ErrorModel
     "calibration_uncertainty": {...}} # optional, see shared.vision.uncertainty

Without an error model the default interval is ``propagated``
(:mod:`shared.vision.uncertainty`): the calibration's stated (or assumed) uncertainty carried
into each camera's distance, plus the spot noise the measurement itself shows, with one
outlying camera rejected.

``R``, ``t`` map rig (world) coordinates into camera coordinates (``x_cam = R x + t``).
Image ``i`` is camera ``i``'s view of the laser spot on the target.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError
from shared.vision.calibration import CalibrationError, pixel_ray
from shared.vision.distance import (
    GeometryError,
    closest_approach,
    direction_from_angles,
    law_of_sines,
    least_squares_point,
)
from shared.vision.laser import SpotDetector, SpotError
from shared.vision.tolerance import ErrorModel, ToleranceError, tolerance_interval
from shared.vision.uncertainty import (
    DEFAULT_UNCERTAINTY,
    CalibrationUncertainty,
    CameraTerms,
    UncertaintyError,
    camera_terms,
    propagate,
)

#: How the distance is computed from the cameras' rays (``--estimator``).
ESTIMATORS = ("closest-approach", "law-of-sines", "least-squares")
#: Interval methods ``measure`` accepts (``propagated`` needs the spots' pixels).
INTERVAL_METHODS = ("calibrated", "propagated", "seed-gamma", "seed-gamma-shortest", "student-t")
#: The consistency check fires when the cameras' chi-square tail probability is below this.
CONSISTENCY_P = 0.001


class RigError(InputError):
    """RIG.json is malformed, or the images do not fit it (the message says where)."""


@dataclass(frozen=True)
class RigCamera:
    name: str
    camera_matrix: NDArray[np.float64]
    dist_coeffs: NDArray[np.float64]
    rotation: NDArray[np.float64]
    translation: NDArray[np.float64]
    image_size: tuple[int, int]


@dataclass(frozen=True)
class Rig:
    laser_origin: NDArray[np.float64]
    laser_direction: NDArray[np.float64]
    cameras: tuple[RigCamera, ...]
    error_model: ErrorModel | None = None
    uncertainty: CalibrationUncertainty | None = None

    @classmethod
    def from_json(cls, data: Any) -> Rig:
        """Validate and read a parsed RIG.json."""
        if not isinstance(data, dict):
            raise RigError("RIG.json must hold a JSON object")
        if data.get("units", "mm") != "mm":
            raise RigError(f"RIG.json units must be 'mm', not {data.get('units')!r}")
        try:
            laser = data["laser"]
            origin = _array(laser["origin"], (3,), "laser.origin")
            direction = _array(laser["direction"], (3,), "laser.direction")
            cams = data["cameras"]
        except (KeyError, TypeError) as exc:
            raise RigError(f"RIG.json lacks {exc}") from exc
        if np.linalg.norm(direction) == 0:
            raise RigError("laser.direction must not be zero")
        if not isinstance(cams, list) or len(cams) < 2:
            raise RigError("RIG.json needs at least 2 cameras")
        cameras = tuple(_camera(c, i) for i, c in enumerate(cams))
        model = None
        if data.get("error_model") is not None:
            try:
                model = ErrorModel.from_json(data["error_model"])
            except ToleranceError as exc:
                raise RigError(str(exc)) from exc
            if model.cameras != len(cameras):
                raise RigError("error_model describes a different number of cameras")
        uncertainty = None
        if data.get("calibration_uncertainty") is not None:
            try:
                uncertainty = CalibrationUncertainty.from_json(data["calibration_uncertainty"])
            except UncertaintyError as exc:
                raise RigError(str(exc)) from exc
        return cls(origin, direction / np.linalg.norm(direction), cameras, model, uncertainty)

    @classmethod
    def load(cls, path: str | Path) -> Rig:
        try:
            return cls.from_json(json.loads(Path(path).read_text()))
        except FileNotFoundError as exc:
            raise RigError(f"cannot read rig file {path}: no such file") from exc
        except json.JSONDecodeError as exc:
            raise RigError(f"rig file {path} is not JSON: {exc}") from exc


def rig_terms(
    rig: Rig, pixels: NDArray[np.float64], uncertainty: CalibrationUncertainty = DEFAULT_UNCERTAINTY
) -> list[CameraTerms]:
    """:func:`~shared.vision.uncertainty.camera_terms` of every camera of ``rig`` at N spots.

    Parameters
    ----------
    rig : Rig
    pixels : ndarray, shape (N, cameras, 2)
        Each camera's spot pixel in each of N measurements, px.
    uncertainty : CalibrationUncertainty, optional
        The calibration's uncertainty (default: the typical figures).
    """
    px = np.asarray(pixels, np.float64)
    return [
        camera_terms(
            c.camera_matrix,
            c.dist_coeffs,
            c.rotation,
            c.translation,
            rig.laser_direction,
            rig.laser_origin,
            px[:, i],
            uncertainty,
        )  # fmt: skip
        for i, c in enumerate(rig.cameras)
    ]


def _array(value: Any, shape: tuple[int, ...], name: str) -> NDArray[np.float64]:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise RigError(f"{name} must be numbers") from exc
    if arr.shape != shape or not np.all(np.isfinite(arr)):
        raise RigError(f"{name} must be finite numbers of shape {shape}")
    return arr


def _camera(c: Any, i: int) -> RigCamera:
    where = f"cameras[{i}]"
    if not isinstance(c, dict):
        raise RigError(f"{where} must be an object")
    try:
        k = _array(c["camera_matrix"], (3, 3), f"{where}.camera_matrix")
        dist = _array(c["dist_coeffs"], (5,), f"{where}.dist_coeffs")
        r = _array(c["R"], (3, 3), f"{where}.R")
        t = _array(c["t"], (3,), f"{where}.t")
        size = _array(c["image_size"], (2,), f"{where}.image_size")
    except KeyError as exc:
        raise RigError(f"{where} lacks {exc}") from exc
    if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
        raise RigError(f"{where}.R is not a rotation matrix")
    return RigCamera(str(c.get("name", f"camera-{i}")), k, dist, r, t, (int(size[0]), int(size[1])))


@dataclass(frozen=True)
class Measurement:
    """One distance measurement (the contract's JSON).

    Attributes
    ----------
    distance_mm : float
        The estimator's distance from the laser source to the spot.
    per_camera_mm : tuple of float
        Each camera's distance (the estimator's per-camera value; ``least-squares`` has
        none of its own and reports the closest-approach values).
    interval_mm : (float, float)
        The tolerance interval, centred on ``distance_mm``.
    confidence : float
        Its nominal probability.
    method : str
        The interval method.
    spots_px : tuple of (float, float)
        The spot's sub-pixel centre in each view (empty for pan/tilt angles).
    estimator : str
        One of :data:`ESTIMATORS`.
    consistency : dict
        The re-measure check (see :func:`consistency`).
    """

    distance_mm: float
    per_camera_mm: tuple[float, ...]
    interval_mm: tuple[float, float]
    confidence: float
    method: str
    spots_px: tuple[tuple[float, float], ...]
    estimator: str = "closest-approach"
    consistency: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return {
            "distance_mm": self.distance_mm,
            "per_camera_mm": list(self.per_camera_mm),
            "interval_mm": list(self.interval_mm),
            "confidence": self.confidence,
            "method": self.method,
            "estimator": self.estimator,
            "spots_px": [list(s) for s in self.spots_px],
            "consistency": self.consistency,
        }


def check_estimator(estimator: str) -> str:
    """``estimator`` if it is one of :data:`ESTIMATORS`, else a RigError naming them."""
    if estimator not in ESTIMATORS:
        raise RigError(f"unknown estimator {estimator!r}; use one of {', '.join(ESTIMATORS)}")
    return estimator


def measure(
    rig: Rig,
    images: Sequence[NDArray[np.uint8]],
    confidence: float = 0.99,
    method: str | None = None,
    detector: SpotDetector | None = None,
    estimator: str = "closest-approach",
) -> Measurement:
    """Distance from the laser source to the spot, with its tolerance interval.

    Parameters
    ----------
    rig : Rig
        The calibrated rig.
    images : sequence of (H, W, 3) uint8 ndarrays
        Image i is camera i's view of the spot.
    confidence : float
        Probability of the interval, a fraction.
    method : str, optional
        Interval method (:data:`INTERVAL_METHODS`); default ``calibrated`` when the rig has an
        error model, else ``propagated``.
    detector : SpotDetector, optional
        The spot finder.
    estimator : str
        ``closest-approach`` (default: each camera's beam point nearest its ray, combined as
        the interval method combines them), ``law-of-sines`` (the seed's eqs. 16/17 in
        vector form, per camera, combined with the same weights) or ``least-squares`` (the
        point nearest all used rays and the beam, projected on the beam). The interval's
        half-widths come from the method; the estimator sets its centre.
    """
    check_estimator(estimator)
    if len(images) != len(rig.cameras):
        raise RigError(f"the rig has {len(rig.cameras)} cameras, got {len(images)} images")
    detector = detector or SpotDetector()
    spots = []
    for cam, image in zip(rig.cameras, images, strict=True):
        h, w = image.shape[:2]
        if (w, h) != cam.image_size:
            raise RigError(
                f"camera {cam.name}: image is {w}x{h}, calibrated for "
                f"{cam.image_size[0]}x{cam.image_size[1]}"
            )
        try:
            spot = detector.find(image)
        except SpotError as exc:
            raise RigError(f"camera {cam.name}: {exc}") from exc
        spots.append((spot.x, spot.y))
    return measure_spots(rig, spots, confidence, method, estimator)


def measure_spots(
    rig: Rig,
    spots_px: Sequence[tuple[float, float]],
    confidence: float = 0.99,
    method: str | None = None,
    estimator: str = "closest-approach",
) -> Measurement:
    """:func:`measure` from the spots' sub-pixel centres, (x, y) px per camera."""
    check_estimator(estimator)
    if len(spots_px) != len(rig.cameras):
        raise RigError(f"the rig has {len(rig.cameras)} cameras, got {len(spots_px)} spots")
    chosen = method or ("calibrated" if rig.error_model is not None else "propagated")
    if chosen not in INTERVAL_METHODS:
        raise RigError(
            f"unknown interval method {chosen!r}; use one of {', '.join(INTERVAL_METHODS)}"
        )
    centres, rays, closest, sines = [], [], [], []
    for cam, spot in zip(rig.cameras, spots_px, strict=True):
        try:
            centre, ray = pixel_ray(
                cam.camera_matrix, cam.dist_coeffs, cam.rotation, cam.translation, spot
            )
            closest.append(closest_approach(centre, ray, rig.laser_direction, rig.laser_origin))
            sines.append(law_of_sines(centre, ray, rig.laser_direction, rig.laser_origin))
        except (GeometryError, CalibrationError) as exc:
            raise RigError(f"camera {cam.name}: {exc}") from exc
        centres.append(centre)
        rays.append(ray)
    n = len(rig.cameras)
    weights = np.full(n, 1.0 / n)
    used = np.ones(n, dtype=bool)
    chi2_p: float | None = None
    if chosen == "propagated":
        unc = rig.uncertainty or DEFAULT_UNCERTAINTY
        terms = rig_terms(rig, np.asarray([spots_px], np.float64), unc)
        try:
            p = propagate(terms, confidence, unc.spot_floor_px)
        except UncertaintyError as exc:
            raise RigError(str(exc)) from exc
        used = p.used[0]
        var = np.array([t.cal_var_mm2[0] for t in terms]) + p.spot_sigma_px[0] ** 2 * np.array(
            [t.gain_mm2[0] for t in terms]
        )
        weights = np.where(used, 1.0 / var, 0.0)
        weights /= weights.sum()
        centre_mm, low, high = float(p.estimate_mm[0]), float(p.low_mm[0]), float(p.high_mm[0])
        chi2_p = float(p.chi2_p[0])
        sd_mm = float(p.sd_mm[0])
    else:
        try:
            iv = tolerance_interval(closest, confidence, chosen, rig.error_model)
        except ToleranceError as exc:
            raise RigError(str(exc)) from exc
        centre_mm, low, high = iv.estimate_mm, iv.low_mm, iv.high_mm
        sd_mm = float(np.std(closest, ddof=1) / np.sqrt(n))
    estimates = {
        "closest-approach": centre_mm,
        "law-of-sines": float(np.sum(weights * np.asarray(sines))),
        "least-squares": _least_squares(rig, centres, rays, used),
    }
    distance = estimates[estimator]
    per_camera = sines if estimator == "law-of-sines" else closest
    names = [cam.name for cam in rig.cameras]
    return Measurement(
        distance_mm=distance,
        per_camera_mm=tuple(float(h) for h in per_camera),
        interval_mm=(distance + low - centre_mm, distance + high - centre_mm),
        confidence=confidence,
        method=chosen,
        spots_px=tuple((float(x), float(y)) for x, y in spots_px),
        estimator=estimator,
        consistency=consistency(estimates, closest, sd_mm, chi2_p, names, used),
    )


def _least_squares(
    rig: Rig, centres: list[NDArray[np.float64]], rays: list[NDArray[np.float64]], used: Any
) -> float:
    """The beam coordinate of the point nearest the used cameras' rays and the beam, mm."""
    keep = [i for i in range(len(centres)) if used[i]]
    origins = np.stack([centres[i] for i in keep] + [rig.laser_origin])
    dirs = np.stack([rays[i] for i in keep] + [rig.laser_direction])
    try:
        point = least_squares_point(origins, dirs)
    except GeometryError as exc:
        raise RigError(str(exc)) from exc
    return float((point - rig.laser_origin) @ rig.laser_direction)


def consistency(
    estimates: dict[str, float],
    per_camera_mm: Sequence[float],
    sd_mm: float,
    chi2_p: float | None,
    names: Sequence[str],
    used: Any,
) -> dict[str, Any]:
    """The re-measure check of one measurement.

    Parameters
    ----------
    estimates : dict
        Each estimator's distance, mm.
    per_camera_mm : sequence of float
        The cameras' closest-approach distances, mm.
    sd_mm : float
        Standard deviation of the combined distance, mm (the interval's).
    chi2_p : float or None
        Tail probability of the cameras' disagreement given their propagated uncertainty
        (``propagated`` only).
    names : sequence of str
        Camera names.
    used : (n,) array_like of bool
        False for a camera rejected as an outlier.

    Returns
    -------
    dict
        ``estimators_mm``, ``estimator_spread_mm`` (max - min), ``camera_spread_mm`` (sample
        sd of the cameras), ``camera_chi2_p``, ``rejected_cameras``, ``remeasure`` (True when
        a camera was rejected, ``camera_chi2_p`` < :data:`CONSISTENCY_P`, or the estimators
        differ by more than ``sd_mm``) and ``reasons``.
    """
    spread = max(estimates.values()) - min(estimates.values())
    rejected = [name for name, u in zip(names, used, strict=True) if not u]
    reasons = []
    if rejected:
        reasons.append(f"camera {', '.join(rejected)} disagrees with the others (rejected)")
    if chi2_p is not None and chi2_p < CONSISTENCY_P:
        reasons.append(f"the cameras disagree beyond their uncertainty (p = {chi2_p:.2g})")
    if spread > sd_mm:
        reasons.append(f"the estimators differ by {spread:.2f} mm (> sd {sd_mm:.2f} mm)")
    return {
        "estimators_mm": estimates,
        "estimator_spread_mm": spread,
        "camera_spread_mm": float(np.std(per_camera_mm, ddof=1)),
        "camera_chi2_p": chi2_p,
        "sd_mm": sd_mm,
        "rejected_cameras": rejected,
        "remeasure": bool(reasons),
        "reasons": reasons,
    }


def measure_angles(
    rig: Rig,
    angles_rad: Sequence[tuple[float, float]],
    confidence: float = 0.99,
    method: str | None = None,
) -> Measurement:
    """Distance from pan/tilt cameras that turned until the spot sat at their image centre.

    ``angles_rad[i] = (theta_i, phi_i)``: camera i's line of sight in the rig frame as the
    seed's eq. (8) spherical angles (theta from the x axis in the xy plane, phi up from that
    plane), radians. The camera centres come from the rig's extrinsics. The interval method
    defaults to ``calibrated`` with an error model, else ``student-t`` (no pixels to
    propagate a calibration through).
    """
    if len(angles_rad) != len(rig.cameras):
        raise RigError(f"the rig has {len(rig.cameras)} cameras, got {len(angles_rad)} angles")
    per_camera = []
    for cam, (theta, phi) in zip(rig.cameras, angles_rad, strict=True):
        centre = -cam.rotation.T @ cam.translation
        try:
            ray = direction_from_angles(theta, phi)
            per_camera.append(closest_approach(centre, ray, rig.laser_direction, rig.laser_origin))
        except GeometryError as exc:
            raise RigError(f"camera {cam.name}: {exc}") from exc
    try:
        interval = tolerance_interval(per_camera, confidence, method, rig.error_model)
    except ToleranceError as exc:
        raise RigError(str(exc)) from exc
    return Measurement(
        distance_mm=interval.estimate_mm,
        per_camera_mm=tuple(per_camera),
        interval_mm=(interval.low_mm, interval.high_mm),
        confidence=confidence,
        method=interval.method,
        spots_px=(),
    )
