"""3-D wound area on the rendered rig: true within a few per cent on a tilted plane and a
limb, where the single-camera projected area is far off; bad input refused."""

from __future__ import annotations

import numpy as np
import pytest

from shared.sim.cross import CrossRig
from shared.sim.scene import PHOTO, Patient, capture
from shared.vision.rig import Rig, measure
from shared.wound.area import AreaError, fit_surface, measure_wound


@pytest.mark.parametrize(("shape", "tilt"), [("plane", (18.0, -12.0)), ("cylinder", (12.0, 0.0))])
def test_area_on_the_skin(shape: str, tilt: tuple[float, float]) -> None:
    sim = CrossRig()
    rig = Rig.from_json(sim.rig_json())
    patient = Patient(shape=shape, distance_mm=420.0, tilt_deg=tilt)  # type: ignore[arg-type]
    distance = measure(rig, [v.image for v in capture(patient, sim, seed=1).views]).distance_mm
    photo = capture(patient, sim, exposure=PHOTO, seed=2)
    g = measure_wound(rig, [v.image for v in photo.views], photo.views[0].wound_mask, distance)
    ours = abs(g.area_mm2 / photo.area_mm2 - 1)
    naive = abs(g.projected_area_mm2 / photo.area_mm2 - 1)  # what one camera would say
    assert ours < 0.03 and ours < naive / 3
    assert 20 < g.width_mm <= g.length_mm < 45 and 80 < g.perimeter_mm < 140


def test_surface_fit_recovers_a_cylinder() -> None:
    rng = np.random.default_rng(0)
    x, y = rng.uniform(-25, 25, 400), rng.uniform(-25, 25, 400)
    z = 400 + 45 - np.sqrt(45**2 - x**2) + rng.normal(0, 0.05, 400)
    surface = fit_surface(np.stack([x, y, z], axis=1))
    assert surface.rms_mm < 0.2
    with pytest.raises(AreaError, match="only 5 skin points"):
        fit_surface(np.zeros((5, 3)))


def test_bad_input() -> None:
    rig = Rig.from_json(CrossRig().rig_json())
    images = [np.zeros((480, 640, 3), np.uint8)] * 4
    with pytest.raises(AreaError, match="got 2 images"):
        measure_wound(rig, images[:2], np.ones((480, 640), bool), 400.0)
    with pytest.raises(AreaError, match="non-empty bool"):
        measure_wound(rig, images, np.zeros((480, 640), bool), 400.0)
    mask = np.zeros((480, 640), bool)
    mask[200:240, 300:340] = True
    with pytest.raises(AreaError, match="skin points matched"):
        measure_wound(rig, images, mask, 400.0)  # a blank picture has no texture to match
