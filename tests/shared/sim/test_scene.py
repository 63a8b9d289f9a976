"""The rendered patient: ground truth that holds, the vision pipeline measuring it, and
interlaced capture with breathing."""

from __future__ import annotations

import numpy as np
import pytest

from shared.sim.cross import CrossRig
from shared.sim.scene import PHOTO, Exposure, Patient, Wound, capture
from shared.vision.rig import Rig, measure

QUIET = Exposure(gain=0.1, laser=0.85, ambient=0.005, noise_levels=0.0)


def test_wound_area_closed_form_matches_integration() -> None:
    wound = Wound(centre=(3.0, -2.0), radius_mm=12.0, amplitudes=(0.2, 0.1), phases=(0.5, 2.0))
    step = 0.05
    u, v = np.meshgrid(np.arange(-30, 36, step), np.arange(-35, 31, step))
    inside = wound.tissue(u.ravel(), v.ravel()) > 0
    assert inside.sum() * step * step == pytest.approx(wound.area_mm2, rel=2e-3)


@pytest.mark.parametrize("shape", ["plane", "cylinder"])
def test_measure_on_rendered_views(shape: str) -> None:
    sim = CrossRig()
    patient = Patient(shape=shape, distance_mm=900.0, tilt_deg=(6.0, -4.0))  # type: ignore[arg-type]
    shot = capture(patient, sim, seed=3)
    result = measure(Rig.from_json(sim.rig_json()), [v.image for v in shot.views])
    assert abs(result.distance_mm - shot.distance_mm) < 1.0
    assert result.interval_mm[0] <= shot.distance_mm <= result.interval_mm[1]
    for view, found in zip(shot.views, result.spots_px, strict=True):
        assert np.hypot(*(np.asarray(found) - view.spot_px)) < 0.3


def test_deterministic_and_masks_consistent() -> None:
    patient = Patient(distance_mm=500.0)
    a, b = capture(patient, seed=9), capture(patient, seed=9)
    assert all(np.array_equal(x.image, y.image) for x, y in zip(a.views, b.views, strict=True))
    view = a.views[0]
    assert np.array_equal(view.wound_mask, view.tissue > 0)
    assert set(np.unique(view.tissue)) <= {-1, 0, 1, 2, 3}
    # Facing the camera at 500 mm, a pixel covers about (500 / fx)^2 mm^2 of skin.
    fx = 900.0
    footprint = (patient.distance_mm / fx) ** 2
    assert view.wound_mask.sum() * footprint == pytest.approx(a.area_mm2, rel=0.1)
    photo = capture(patient, exposure=PHOTO, seed=9).views[0].image
    # Granulation is redder than skin in the photograph.
    red = photo[..., 2].astype(float) - photo[..., 1]
    assert red[view.tissue == 1].mean() > red[view.tissue == 0].mean() + 30


def test_interlaced_fields_come_from_two_instants() -> None:
    patient = Patient(distance_mm=600.0, breathing_mm=4.0, breathing_s=1.0)
    t = 0.1
    inter = capture(patient, interlaced=True, time_s=t, exposure=QUIET).views[0].image
    first = capture(patient, time_s=t, exposure=QUIET).views[0].image
    second = capture(patient, time_s=t + 1 / 60, exposure=QUIET).views[0].image
    assert np.array_equal(inter[0::2], first[0::2])
    assert np.array_equal(inter[1::2], second[1::2])
    assert not np.array_equal(first, second)  # the skin moved between the fields
