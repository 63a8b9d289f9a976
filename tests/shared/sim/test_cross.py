"""The simulated cross: spot observations are geometrically exact without noise or bias."""

from __future__ import annotations

import numpy as np
import pytest

from shared.sim.cross import CrossRig
from shared.vision.calibration import pixel_ray
from shared.vision.distance import closest_approach
from shared.vision.rig import Rig


@pytest.mark.parametrize("distance", [500.0, 1000.0, 1500.0])
def test_noise_free_spots_give_the_true_distance(distance: float) -> None:
    sim = CrossRig(bias_px=((0.0, 0.0),) * 4)
    rig = Rig.from_json(sim.rig_json())
    px = sim.spot_pixels(distance, 0.0, np.random.default_rng(0))[0]
    for cam, uv in zip(rig.cameras, px, strict=True):
        c, d = pixel_ray(cam.camera_matrix, cam.dist_coeffs, cam.rotation, cam.translation, uv)
        assert closest_approach(c, d, rig.laser_direction) == pytest.approx(distance, rel=1e-6)


def test_deterministic_given_a_seed() -> None:
    sim = CrossRig()
    a = sim.spot_pixels(1000.0, 0.3, np.random.default_rng(4), trials=5)
    b = sim.spot_pixels(1000.0, 0.3, np.random.default_rng(4), trials=5)
    assert a.shape == (5, 4, 2) and np.array_equal(a, b)
