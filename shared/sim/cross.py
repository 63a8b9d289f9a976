"""The seed's four-camera cross around the laser, and what its cameras see of the spot.

Rig frame: laser at the origin firing along ``laser_direction`` (roughly +z), cameras at
``+-baseline`` on the y and x axes, each aimed at a point ``aim_mm`` ahead, x right, y down,
z forward in each camera (OpenCV's convention). Deterministic given a seed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

DEFAULT_K = ((900.0, 0.0, 320.0), (0.0, 900.0, 240.0), (0.0, 0.0, 1.0))
DEFAULT_DIST = (-0.05, 0.01, 0.0, 0.0, 0.0)


def look_at(
    centre: NDArray[np.float64], target: NDArray[np.float64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(R, t) of a camera at ``centre`` looking at ``target`` (x_cam = R x + t)."""
    z = (target - centre) / np.linalg.norm(target - centre)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    r = np.stack([x, y, z])
    return r, -r @ centre


@dataclass(frozen=True)
class CrossRig:
    """A simulated rig: geometry plus each camera's systematic spot error (pixels).

    Attributes
    ----------
    baseline_mm : float
        Distance of each camera from the laser.
    aim_mm : float
        Where the cameras' optical axes cross the beam.
    laser_direction : (3,) tuple of float
        The beam (need not be unit).
    bias_px : (4, 2) tuple
        Each camera's fixed offset of the measured spot centre (calibration residual), px.
    """

    baseline_mm: float = 100.0
    aim_mm: float = 1000.0
    laser_direction: tuple[float, float, float] = (0.02, -0.01, 1.0)
    bias_px: tuple[tuple[float, float], ...] = (
        (0.15, -0.05),
        (-0.1, 0.1),
        (0.05, 0.12),
        (-0.12, -0.08),
    )

    @property
    def beam(self) -> NDArray[np.float64]:
        d = np.asarray(self.laser_direction, np.float64)
        return d / np.linalg.norm(d)

    def cameras(self) -> list[dict[str, Any]]:
        """The cameras as RIG.json entries."""
        aim = self.aim_mm * np.array([0.0, 0.0, 1.0])
        out = []
        for name, c in (
            ("c1", (0, 1, 0)),
            ("c2", (0, -1, 0)),
            ("c3", (1, 0, 0)),
            ("c4", (-1, 0, 0)),
        ):
            r, t = look_at(self.baseline_mm * np.asarray(c, np.float64), aim)
            out.append(
                {
                    "name": name,
                    "camera_matrix": [list(row) for row in DEFAULT_K],
                    "dist_coeffs": list(DEFAULT_DIST),
                    "R": r.tolist(),
                    "t": t.tolist(),
                    "image_size": [640, 480],
                }
            )
        return out

    def rig_json(self) -> dict[str, Any]:
        return {
            "units": "mm",
            "laser": {"origin": [0.0, 0.0, 0.0], "direction": list(self.laser_direction)},
            "cameras": self.cameras(),
        }

    def spot_pixels(
        self, distance_mm: float, noise_px: float, rng: np.random.Generator, trials: int = 1
    ) -> NDArray[np.float64]:
        """Measured spot centres, (trials, 4, 2) px: truth + camera bias + Gaussian noise."""
        spot = (distance_mm * self.beam)[None]
        k, dist = np.asarray(DEFAULT_K), np.asarray(DEFAULT_DIST)
        truth = np.stack(
            [
                cv2.projectPoints(
                    spot, cv2.Rodrigues(np.asarray(c["R"]))[0], np.asarray(c["t"]), k, dist
                )[0].reshape(2)
                for c in self.cameras()
            ]
        )
        noise = noise_px * rng.standard_normal((trials, 4, 2))
        measured = truth[None] + np.asarray(self.bias_px)[None] + noise
        return np.asarray(measured, dtype=np.float64)


@dataclass(frozen=True)
class CalibrationOffset:
    """How far the true cameras are from the rig's calibration: per-axis standard deviations.

    Attributes
    ----------
    focal_rel : float
        Common scale of fx, fy (fraction).
    principal_point_px : float
        cx and cy each, px.
    rotation_rad : float
        Orientation about each camera axis, rad.
    position_mm : float
        Each coordinate of the camera centre, mm.
    """

    focal_rel: float = 0.0
    principal_point_px: float = 0.0
    rotation_rad: float = 0.0
    position_mm: float = 0.0


def project(
    points: NDArray[np.float64],
    k: NDArray[np.float64],
    rotation: NDArray[np.float64],
    centre: NDArray[np.float64],
    dist: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """OpenCV's pinhole + distortion projection, batched.

    Parameters
    ----------
    points : (N, 3) ndarray
        World points, mm.
    k : (N, 3, 3) or (3, 3) ndarray
        Camera matrices, px.
    rotation : (N, 3, 3) or (3, 3) ndarray
        World-to-camera rotations.
    centre : (N, 3) or (3,) ndarray
        Camera centres, mm.
    dist : (5,) ndarray, optional
        k1, k2, p1, p2, k3 (default :data:`DEFAULT_DIST`).

    Returns
    -------
    (N, 2) ndarray
        Pixels.
    """
    k1, k2, p1, p2, k3 = np.asarray(DEFAULT_DIST if dist is None else dist, np.float64)
    r = np.broadcast_to(rotation, (len(points), 3, 3))
    kk = np.broadcast_to(k, (len(points), 3, 3))
    cam = np.einsum("nij,nj->ni", r, points - centre)
    x, y = cam[:, 0] / cam[:, 2], cam[:, 1] / cam[:, 2]
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    u = kk[:, 0, 0] * xd + kk[:, 0, 1] * yd + kk[:, 0, 2]
    v = kk[:, 1, 1] * yd + kk[:, 1, 2]
    return np.stack([u, v], axis=1)


TrueCamera = tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]


def draw_cameras(
    sim: CrossRig, n: int, error: CalibrationOffset, rng: np.random.Generator
) -> list[TrueCamera]:
    """N true rigs, each as far from the calibration as ``error`` says.

    Returns
    -------
    list of 4 (k, r, centre)
        Per camera: (N, 3, 3) camera matrices, (N, 3, 3) world-to-camera rotations and
        (N, 3) centres (mm).
    """
    from scipy.spatial.transform import Rotation

    out = []
    for cam in sim.cameras():
        r0, t0 = np.asarray(cam["R"]), np.asarray(cam["t"])
        k = np.broadcast_to(np.asarray(DEFAULT_K), (n, 3, 3)).copy()
        scale = 1.0 + error.focal_rel * rng.standard_normal(n)
        k[:, 0, 0] *= scale
        k[:, 1, 1] *= scale
        k[:, :2, 2] += error.principal_point_px * rng.standard_normal((n, 2))
        turn = Rotation.from_rotvec(error.rotation_rad * rng.standard_normal((n, 3))).as_matrix()
        centre = -r0.T @ t0 + error.position_mm * rng.standard_normal((n, 3))
        out.append((k, turn @ r0, centre))
    return out


def project_spots(
    sim: CrossRig, cameras: list[TrueCamera], distances_mm: NDArray[np.float64]
) -> NDArray[np.float64]:
    """(N, 4, 2) px: the spot at each of the N distances in the N true rigs of
    :func:`draw_cameras`, without noise or bias."""
    d = np.asarray(distances_mm, np.float64).ravel()
    points = d[:, None] * sim.beam[None]
    return np.stack([project(points, k, r, c) for k, r, c in cameras], axis=1)


def true_spot_pixels(
    sim: CrossRig,
    distances_mm: NDArray[np.float64],
    error: CalibrationOffset,
    rng: np.random.Generator,
) -> NDArray[np.float64]:
    """Where the spot at each distance appears in cameras whose calibration is off.

    Each of the N measurements draws its own true cameras (N rigs, each as far from the
    calibration as ``error`` says, :func:`draw_cameras`); the rig's RIG.json
    (:meth:`CrossRig.rig_json`) keeps the nominal values. Returns (N, 4, 2) px, without spot
    noise or :attr:`CrossRig.bias_px`.
    """
    d = np.asarray(distances_mm, np.float64).ravel()
    return project_spots(sim, draw_cameras(sim, d.size, error, rng), d)
