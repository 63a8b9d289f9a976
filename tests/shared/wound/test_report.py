"""The visit report end to end on the simulated rig: `telemed sim patient` views ->
`telemed wound report` JSON (3-D area, tissue, redness, progress) and picture."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.sim.cross import CrossRig
from shared.sim.scene import (
    PHOTO,
    Capture,
    Card,
    Patient,
    Swelling,
    Wound,
    beside,
    capture,
    illuminant,
)
from shared.vision.rig import Rig
from shared.wound import volume
from shared.wound.colour import (
    CARD_BGR,
    SKIN_BGR,
    infected_regions,
    infection_grade,
    lab,
    normalise_visit,
)
from shared.wound.report import analyse, colour_reference
from tests.conftest import run_telemed


def test_report_cli(tmp_path: Path) -> None:
    views = tmp_path / "views"
    made = run_telemed(
        "sim", "patient", str(views), "--photo", "--distance-mm", "420", "--shape", "cylinder"
    )
    assert made.returncode == 0, made.stderr
    truth = json.loads((views / "truth.json").read_text())
    (tmp_path / "rig.json").write_text(json.dumps(CrossRig().rig_json()))
    (tmp_path / "history.json").write_text(json.dumps([[0, 1400.0], [14, 1000.0]]))
    out_json, out_png = tmp_path / "r.json", tmp_path / "r.png"
    proc = run_telemed(
        "wound", "report", *[str(views / f"view-{i}.png") for i in range(1, 5)],
        "--rig", str(tmp_path / "rig.json"), "--distance-mm", str(truth["distance_mm"]),
        "--mask", str(views / "mask-1.png"), "--history", str(tmp_path / "history.json"),
        "--day", "28", "--out-json", str(out_json), "--out-image", str(out_png),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out_json.read_text())
    assert abs(result["area_mm2"] / truth["wound_area_mm2"] - 1) < 0.03
    assert abs(sum(result["tissue_fractions"].values()) - 1) < 1e-9
    assert result["redness"]["grade"] == 0
    assert result["colour_reference"]["reference"] == "far-skin"
    assert result["progress"]["par_pct"] > 0 and result["progress"]["healing_day"] > 28
    assert len(result["history"]) == 3
    # The next visit, compared with this one.
    again = run_telemed(
        "wound", "report", *[str(views / f"view-{i}.png") for i in range(1, 5)],
        "--rig", str(tmp_path / "rig.json"), "--distance-mm", str(truth["distance_mm"]),
        "--mask", str(views / "mask-1.png"), "--previous", str(out_json), "--day", "35",
        "--out-json", str(tmp_path / "r2.json"), "--out-image", str(tmp_path / "r2.png"),
    )  # fmt: skip
    assert again.returncode == 0, again.stderr
    changes = json.loads((tmp_path / "r2.json").read_text())["changes_since_previous"]
    # The same wound again: every class's change is ~0, not only their sum (which is 0 by
    # construction, the fractions summing to 1).
    assert max(abs(d) for d in changes["tissue_fraction"].values()) < 1e-9
    assert max(abs(d) for d in changes["tissue_mm2"].values()) < 1e-6
    assert abs(changes["redness_delta_a"]) < 1e-9
    assert changes["infection_grade"] == 0
    picture = cv2.imread(str(out_png))
    assert picture is not None and picture.shape[1] > 640
    bad = run_telemed(
        "wound",
        "report",
        str(views / "view-1.png"),
        "--rig",
        str(tmp_path / "rig.json"),
        "--distance-mm",
        "420",
        "--out-json",
        str(out_json),
        "--out-image",
        str(out_png),
    )
    assert bad.returncode == 1 and "4 cameras, got 1" in bad.stderr


WARM = replace(PHOTO, gain=0.5, illuminant_bgr=illuminant(4000.0))
#: The simulated rig's photograph scale at 300 mm, px/mm.
SCALE = 900.0 / 300.0


def _warm_visit(
    wound: Wound, regions: tuple[Swelling, ...] = (), cameras: tuple[int, ...] = (0, 1, 2, 3)
) -> Capture:
    """``wound`` with a grey card beside it, 300 mm away, under warm dim light."""
    patient = Patient(distance_mm=300.0, wound=wound, card=Card(), regions=regions)
    return capture(patient, exposure=WARM, seed=4, cameras=cameras)


def test_colour_reference_card_far_skin_and_fallback() -> None:
    """The visit's colour reference: the card where its mask is given, else the far skin;
    where neither is found the photograph is graded as taken and the JSON says why; the
    previous visit's target is kept when it used the same kind of reference."""
    view = _warm_visit(Wound(erythema=0.9), cameras=(0,)).views[0]
    mask = view.wound_mask
    assert view.card_mask is not None
    card, how = colour_reference(view.image, mask, SCALE, view.card_mask)
    assert how["reference"] == "card" and how["target_bgr"] == list(CARD_BGR)
    assert np.abs(card[view.card_mask].mean(axis=0) - CARD_BGR).max() < 3
    skin, how = colour_reference(view.image, mask, SCALE)
    assert how["reference"] == "far-skin" and how["target_bgr"] == list(SKIN_BGR)
    expected, _ = normalise_visit(view.image, mask, SCALE)
    assert np.array_equal(skin, expected)
    # Warm light: blue lifted most, red least, to undo it.
    gains = how["gains"]
    assert isinstance(gains, list) and gains[0] > gains[1] > gains[2] > 1
    # The previous visit's far-skin target is this visit's; a card's is not.
    mine = (150.0, 170.0, 205.0)
    before: dict[str, dict[str, object]] = {
        "colour_reference": {"reference": "far-skin", "target_bgr": list(mine)}
    }
    _, how = colour_reference(view.image, mask, SCALE, previous=before)
    assert how["target_bgr"] == list(mine)
    before["colour_reference"]["reference"] = "card"
    _, how = colour_reference(view.image, mask, SCALE, previous=before)
    assert how["target_bgr"] == list(SKIN_BGR)
    # No far skin in view (the wound fills the frame but for a thin border): graded as taken.
    huge = np.ones_like(mask)
    huge[:4] = False
    same, how = colour_reference(view.image, huge, SCALE)
    assert same is view.image
    assert how["reference"] == "none" and "far skin" in str(how["reason"])


def test_report_grades_the_normalised_photograph(monkeypatch: pytest.MonkeyPatch) -> None:
    """``analyse`` under warm dim light: the redness and the wound bed's a* come from the
    normalised photograph, whose grade is the reference light's (2) where the raw one's is 1;
    the infected regions too, and the regions' 3-D measurement is handed it as their colour
    photograph; the JSON says how it was normalised."""
    rig = Rig.from_json(CrossRig().rig_json())
    shot = _warm_visit(Wound(erythema=0.9))
    views = [v.image for v in shot.views]
    mask = shot.views[0].wound_mask
    scale = 900.0 / shot.distance_mm
    result = analyse(rig, views, mask, shot.distance_mm)
    normalised, how = normalise_visit(views[0], mask, scale)
    assert result["colour_reference"] == how.to_json()
    graded = infection_grade(normalised, mask, scale)
    assert result["redness"]["delta_a"] == pytest.approx(graded.delta_a, abs=1e-9)
    assert result["redness"]["grade"] == 2 and infection_grade(views[0], mask, scale).grade == 1
    bed = float(lab(normalised)[..., 1][mask].mean())
    assert result["redness"]["wound_bed_a"] == pytest.approx(bed, abs=1e-6)
    # A small swelling (its 3-D measurement replaced by a recorder) and the card's mask.
    wound = Wound()
    shot = _warm_visit(wound, (beside(wound, 0.0, 60.0, 1.5),))
    views = [v.image for v in shot.views]
    mask, card = shot.views[0].wound_mask, shot.views[0].card_mask
    handed: dict[str, object] = {}

    def recorder(*args: object, **kwargs: object) -> list[object]:
        handed.update(kwargs)
        return []

    monkeypatch.setattr(volume, "measure_regions", recorder)
    result = analyse(rig, views, mask, shot.distance_mm, card_mask=card)
    assert result["colour_reference"]["reference"] == "card"
    normalised, _ = normalise_visit(views[0], mask, scale, card)
    assert np.array_equal(np.asarray(handed["photo"]), normalised)
    regions = infected_regions(normalised, mask, scale)
    assert len(regions) == 1 and result["infection"]["regions"] == 0
