"""Infected regions in 3-D on the rendered rig: a swelling's and a crater's volume and area on
the skin recovered, a flat red patch of volume ~0; the grade from colour and volume; the
report's regions carry what the progress series reads.

The bounds are this scene's (1.5-2 mm high regions of 40-120 mm^2: 14 % and 27 % off); over
the benchmark's grid (``telemed bench wound --only volume``) the volume's median error is
8.2 % (plane) and 16.8 % (limb), the limb above the issue's 15 %: the 20 mm^2 regions sit
under the points' height noise (21.3 % median over both surfaces, against 6.2 % at 200 mm^2).
The skin's order around a region is chosen on its ring: a plane on flat skin, a quadratic on
the limb."""

from __future__ import annotations

import numpy as np
import pytest

from shared.sim.cross import CrossRig
from shared.sim.scene import PHOTO, Capture, Patient, Swelling, Wound, beside, capture
from shared.vision.rig import Rig
from shared.wound.area import _poly, fit_surface
from shared.wound.history import region_totals
from shared.wound.volume import (
    RegionGeometry,
    _cylinder_skin,
    _skin_order,
    grade,
    measure_regions,
    summary,
    volume_grade,
)

WOUND = Wound()
REGIONS = (
    beside(WOUND, 0.0, 120.0, 2.0),  # a swelling
    beside(WOUND, 1.7, 40.0, -1.5),  # a crater
    beside(WOUND, -1.6, 80.0, 0.0),  # a flat red patch
)


@pytest.fixture(scope="module")
def measured() -> tuple[Capture, list[RegionGeometry]]:
    patient = Patient(distance_mm=400.0, tilt_deg=(10.0, -8.0), wound=WOUND, regions=REGIONS)
    shot = capture(patient, exposure=PHOTO, seed=3)
    rig = Rig.from_json(CrossRig().rig_json())
    view = shot.views[0]
    found = measure_regions(rig, [v.image for v in shot.views], view.wound_mask, shot.distance_mm)
    return shot, found


def _match(shot: Capture, region: RegionGeometry) -> int:
    """The simulated region under a measured one (the most pixels of its box)."""
    labels = shot.views[0].region_labels
    assert labels is not None
    x, y, w, h = region.colour.bbox
    ids, counts = np.unique(labels[y : y + h, x : x + w], return_counts=True)
    keep = ids > 0
    return int(ids[keep][np.argmax(counts[keep])]) - 1


def test_volume_and_area_on_the_skin(measured: tuple[Capture, list[RegionGeometry]]) -> None:
    shot, found = measured
    assert len(found) == 3
    errors = []
    for region in found:
        truth = shot.regions[_match(shot, region)]
        assert abs(region.area_3d_mm2 / float(truth["area_mm2"]) - 1) < 0.05
        if truth["kind"] == "flat":
            assert region.kind == "flat" and region.volume_mm3 < 0.1 * region.area_3d_mm2
            continue
        assert region.kind == truth["kind"]
        errors.append(abs(region.volume_mm3 / float(truth["volume_mm3"]) - 1))
    assert max(errors) < 0.3


def test_grades_and_totals(measured: tuple[Capture, list[RegionGeometry]]) -> None:
    _, found = measured
    for region in found:
        assert region.grade_colour == region.colour.grade
        assert region.grade == max(region.grade_colour, region.grade_volume)
        assert grade(region.grade_colour, region.volume_mm3, "colour") == region.grade_colour
    whole = summary(found, ring_grade=0)
    assert whole["grade"] == max(r.grade for r in found)
    rows = [r.to_json() for r in found]
    area, volume = region_totals(rows)
    assert area == pytest.approx(whole["infected_area_3d_mm2"], abs=0.05)
    assert volume == pytest.approx(whole["infected_volume_mm3"], abs=0.05)


def test_volume_grade_steps() -> None:
    assert [volume_grade(v) for v in (0.0, 4.9, 5.0, 30.0, 100.0, -120.0)] == [0, 0, 1, 2, 3, 3]
    assert grade(1, 120.0) == 3 and grade(2, 1.0) == 2 and grade(1, 120.0, "colour") == 1
    with pytest.raises(ValueError, match="unknown grade method"):
        grade(1, 1.0, "volume")  # type: ignore[arg-type]


@pytest.mark.parametrize("shape", ["plane", "cylinder"])
def test_simulated_relief_is_exact(shape: str) -> None:
    """The rendered surface carries the closed-form relief: the ray along the axis meets the
    swelling's top, and the profile integrates to the stated volume."""
    bump = Swelling((0.0, 0.0), area_mm2=50.0, height_mm=-2.0)
    surface = Patient(shape=shape, distance_mm=400.0, regions=(bump,)).surface()  # type: ignore[arg-type]
    s, u, v = surface.intersect(np.zeros(3), np.array([[0.0, 0.0, 1.0]]))
    assert s[0] == pytest.approx(402.0) and abs(u[0]) < 1e-9 and abs(v[0]) < 1e-9
    step = 0.02
    gu, gv = np.meshgrid(np.arange(-5, 5, step), np.arange(-5, 5, step))
    heights = bump.height(gu.ravel(), gv.ravel())
    assert -heights.sum() * step * step == pytest.approx(bump.volume_mm3, rel=1e-3)
    assert bump.inside(gu.ravel(), gv.ravel()).sum() * step * step == pytest.approx(50.0, rel=2e-3)


def test_skin_order_follows_the_curvature() -> None:
    """A ring of skin points (2 mm grid, 0.2 mm noise) 6-18 mm about a region: flat skin
    (tilted) gets a plane, the limb (radius 45 mm) a quadratic."""
    rng = np.random.default_rng(5)
    gx, gy = np.meshgrid(np.arange(-18.0, 18.1, 0.9), np.arange(-18.0, 18.1, 0.9))
    r = np.hypot(gx, gy)
    x, y = gx[(r > 6) & (r < 18)], gy[(r > 6) & (r < 18)]
    noise = rng.normal(0.0, 0.2, x.shape)
    flat = np.stack([x, y, 400 + 0.15 * x - 0.1 * y + noise], axis=1)
    limb = np.stack([x, y, 400 + 45 - np.sqrt(45**2 - x**2) + noise], axis=1)
    assert _skin_order(flat, fit_surface(flat, order=2)) == 1
    assert _skin_order(limb, fit_surface(limb, order=2)) == 2


def test_cylinder_skin_follows_a_limb() -> None:
    """The (not default) cylinder skin: fitted to a noisy ring on a 45 mm limb, its level
    under the hole is exact where the quadratic's carries the limb's quartic term."""
    rng = np.random.default_rng(0)
    theta, along = rng.uniform(-0.45, 0.45, 3000), rng.uniform(-20, 20, 3000)
    points = np.stack([45 * np.sin(theta), along, 45 * np.cos(theta) - 45], axis=1)
    a = 0.3
    tilt = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    points = points @ tilt.T + np.array([5.0, 3.0, 400.0])
    ring = np.hypot(points[:, 0] - 5, points[:, 1] - 3) > 8
    noisy = points + rng.normal(0, 0.05, points.shape)
    quadratic = fit_surface(noisy[ring], order=2)
    cylinder = _cylinder_skin(noisy[ring], quadratic, 20.0)
    assert cylinder is not None
    errors = []
    for skin in (quadratic, cylinder):
        local = (points[~ring] - skin.origin) @ skin.axes.T
        errors.append(abs(float(np.mean(local[:, 2] - _poly(skin.coeffs, *local[:, :2].T)))))
    assert errors[1] < 0.005 < 0.01 < errors[0]
    assert _cylinder_skin(noisy[ring], fit_surface(noisy[ring], order=1), 20.0) is None
