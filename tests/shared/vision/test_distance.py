"""Distance resolution: the seed's formulas, the general law of sines, ray intersection."""

from __future__ import annotations

import numpy as np
import pytest

from shared.vision.distance import (
    GeometryError,
    closest_approach,
    direction_from_angles,
    law_of_sines,
    least_squares_point,
    seed_h_y_axis,
)

Y = np.array([0.0, 1.0, 0.0])


def seed_rig(h: float, baseline: float, tilt: np.ndarray) -> dict[str, np.ndarray]:
    """The seed's cross: laser at the origin, cameras at +-b on Y and X; target at h along
    a slightly tilted beam."""
    u0 = tilt / np.linalg.norm(tilt)
    target = h * u0
    cams = {
        "c1": np.array([0.0, baseline, 0.0]),
        "c2": np.array([0.0, -baseline, 0.0]),
        "c3": np.array([baseline, 0.0, 0.0]),
        "c4": np.array([-baseline, 0.0, 0.0]),
    }
    return {"u0": u0, "target": target, **cams}


def angles_of(v: np.ndarray) -> tuple[float, float]:
    v = v / np.linalg.norm(v)
    return float(np.arctan2(v[1], v[0])), float(np.arcsin(v[2]))


@pytest.mark.parametrize("h", [500.0, 1000.0, 1500.0])
@pytest.mark.parametrize("tilt", [(0.0, 0.0, 1.0), (0.05, -0.03, 1.0), (-0.1, 0.08, 1.0)])
def test_law_of_sines_equals_seed_16_17_in_the_seed_geometry(
    h: float, tilt: tuple[float, float, float]
) -> None:
    rig = seed_rig(h, 120.0, np.array(tilt))
    theta0, phi0 = angles_of(rig["u0"])
    alpha0 = np.arccos(np.sin(theta0) * np.cos(phi0))  # eq. (11), i = 0
    for cam, side in (("c1", 1), ("c2", -1)):
        ray = rig["target"] - rig[cam]
        theta, phi = angles_of(ray)
        assert np.allclose(direction_from_angles(theta, phi), ray / np.linalg.norm(ray))
        alpha = np.arccos(np.sin(theta) * np.cos(phi))  # eq. (11)
        seed = seed_h_y_axis(120.0, alpha, alpha0, side)
        general = law_of_sines(rig[cam], ray, rig["u0"])
        assert seed == pytest.approx(h, rel=1e-9) and general == pytest.approx(seed, rel=1e-9)


def test_every_camera_of_the_cross_agrees_without_noise() -> None:
    rig = seed_rig(1000.0, 120.0, np.array([0.04, 0.02, 1.0]))
    for cam in ("c1", "c2", "c3", "c4"):
        ray = rig["target"] - rig[cam]
        assert law_of_sines(rig[cam], ray, rig["u0"]) == pytest.approx(1000.0, rel=1e-9)
        assert closest_approach(rig[cam], ray, rig["u0"]) == pytest.approx(1000.0, rel=1e-9)
    origins = [np.zeros(3)] + [rig[c] for c in ("c1", "c2", "c3", "c4")]
    dirs = [rig["u0"]] + [rig["target"] - rig[c] for c in ("c1", "c2", "c3", "c4")]
    assert np.allclose(least_squares_point(origins, dirs), rig["target"], atol=1e-6)


def test_noisy_rays_error_at_one_metre() -> None:
    """Angular noise of 0.1 mrad per camera (a fraction of a pixel): error well under 10 mm."""
    rng = np.random.default_rng(3)
    rig = seed_rig(1000.0, 120.0, np.array([0.0, 0.0, 1.0]))
    errors = []
    for _ in range(2000):
        for cam in ("c1", "c2", "c3", "c4"):
            ray = rig["target"] - rig[cam]
            ray = ray / np.linalg.norm(ray) + 1e-4 * rng.standard_normal(3)
            errors.append(closest_approach(rig[cam], ray, rig["u0"]) - 1000.0)
    assert np.median(np.abs(errors)) < 1.0 and np.max(np.abs(errors)) < 10.0


def test_degenerate_geometry_is_refused() -> None:
    with pytest.raises(GeometryError, match="parallel"):
        closest_approach([0, 100, 0], [0, 0, 1], [0, 0, 1])
    with pytest.raises(GeometryError, match="no baseline"):
        law_of_sines([0, 0, 0], [0, 0, 1], [0, 0, 1])
    with pytest.raises(GeometryError, match="do not meet"):
        law_of_sines([0, 100, 0], [0, 1, 1], [0, 0, 1])
    with pytest.raises(GeometryError, match="behind"):
        closest_approach([0, 100, 0], [0, 1, -1], [0, 0, 1])
    with pytest.raises(GeometryError, match="non-zero"):
        closest_approach([0, 100, 0], [0, 0, 0], [0, 0, 1])
    with pytest.raises(GeometryError, match="at least two"):
        least_squares_point([[0, 0, 0]], [[0, 0, 1]])
    with pytest.raises(GeometryError, match="side"):
        seed_h_y_axis(100.0, 1.0, 1.2, 0)
