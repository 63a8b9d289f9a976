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
