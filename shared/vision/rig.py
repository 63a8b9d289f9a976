"""The camera rig (RIG.json) and the distance measurement it makes (``telemed vision measure``).

RIG.json, millimetres, rig frame centred on the laser::

    {"units": "mm",
     "laser": {"origin": [x, y, z], "direction": [x, y, z]},
     "cameras": [{"name": str, "camera_matrix": 3x3, "dist_coeffs": [k1, k2, p1, p2, k3],
                  "R": 3x3, "t": [3], "image_size": [w, h]}, ...],
     "error_model": {...}}            # optional, see shared.vision.tolerance.ErrorModel

``R``, ``t`` map rig (world) coordinates into camera coordinates (``x_cam = R x + t``).
Image ``i`` is camera ``i``'s view of the laser spot on the target.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError
from shared.vision.calibration import CalibrationError, pixel_ray
from shared.vision.distance import GeometryError, closest_approach, direction_from_angles
from shared.vision.laser import SpotDetector, SpotError
from shared.vision.tolerance import ErrorModel, ToleranceError, tolerance_interval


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
        return cls(origin, direction / np.linalg.norm(direction), cameras, model)

    @classmethod
    def load(cls, path: str | Path) -> Rig:
        try:
            return cls.from_json(json.loads(Path(path).read_text()))
        except FileNotFoundError as exc:
            raise RigError(f"cannot read rig file {path}: no such file") from exc
        except json.JSONDecodeError as exc:
            raise RigError(f"rig file {path} is not JSON: {exc}") from exc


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
    """One distance measurement (the contract's JSON)."""

    distance_mm: float
    per_camera_mm: tuple[float, ...]
    interval_mm: tuple[float, float]
    confidence: float
    method: str
    spots_px: tuple[tuple[float, float], ...]

    def to_json(self) -> dict[str, Any]:
        return {
            "distance_mm": self.distance_mm,
            "per_camera_mm": list(self.per_camera_mm),
            "interval_mm": list(self.interval_mm),
            "confidence": self.confidence,
            "method": self.method,
            "spots_px": [list(s) for s in self.spots_px],
        }


def measure(
    rig: Rig,
    images: Sequence[NDArray[np.uint8]],
    confidence: float = 0.99,
    method: str | None = None,
    detector: SpotDetector | None = None,
) -> Measurement:
    """Distance from the laser source to the spot, with its tolerance interval.

    Each camera's estimate is the point of the beam nearest the camera's ray through the
    spot's sub-pixel centre; the interval method defaults to ``calibrated`` when the rig has
    an error model, else ``student-t``.
    """
    if len(images) != len(rig.cameras):
        raise RigError(f"the rig has {len(rig.cameras)} cameras, got {len(images)} images")
    detector = detector or SpotDetector()
    per_camera, spots = [], []
    for cam, image in zip(rig.cameras, images, strict=True):
        h, w = image.shape[:2]
        if (w, h) != cam.image_size:
            raise RigError(
                f"camera {cam.name}: image is {w}x{h}, calibrated for "
                f"{cam.image_size[0]}x{cam.image_size[1]}"
            )
        try:
            spot = detector.find(image)
            centre, ray = pixel_ray(
                cam.camera_matrix, cam.dist_coeffs, cam.rotation, cam.translation, (spot.x, spot.y)
            )
            per_camera.append(closest_approach(centre, ray, rig.laser_direction, rig.laser_origin))
        except (SpotError, GeometryError, CalibrationError) as exc:
            raise RigError(f"camera {cam.name}: {exc}") from exc
        spots.append((spot.x, spot.y))
    return _interval(rig, per_camera, confidence, method, tuple(spots))


def measure_angles(
    rig: Rig,
    angles_rad: Sequence[tuple[float, float]],
    confidence: float = 0.99,
    method: str | None = None,
) -> Measurement:
    """Distance from pan/tilt cameras that turned until the spot sat at their image centre.

    ``angles_rad[i] = (theta_i, phi_i)``: camera i's line of sight in the rig frame as the
    seed's eq. (8) spherical angles (theta from the x axis in the xy plane, phi up from that
    plane), radians. The camera centres come from the rig's extrinsics.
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
    return _interval(rig, per_camera, confidence, method, ())


def _interval(
    rig: Rig,
    per_camera: list[float],
    confidence: float,
    method: str | None,
    spots: tuple[tuple[float, float], ...],
) -> Measurement:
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
        spots_px=spots,
    )
