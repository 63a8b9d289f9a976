"""`telemed wound report --card-mask`: the grey card's mask given on the command line is the
visit's colour reference; a missing, unreadable or wrong-size mask is refused in one line."""

from __future__ import annotations

import json
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from shared.sim.cross import CrossRig
from shared.sim.scene import PHOTO, Card, Patient, Wound, capture, illuminant
from shared.wound.colour import CARD_BGR
from tests.conftest import run_telemed


def test_report_card_mask(tmp_path: Path) -> None:
    warm = replace(PHOTO, gain=0.5, illuminant_bgr=illuminant(4000.0))
    patient = Patient(distance_mm=300.0, wound=Wound(erythema=0.9), card=Card())
    shot = capture(patient, exposure=warm, seed=4)
    views = []
    for i, view in enumerate(shot.views, 1):
        views.append(str(tmp_path / f"view-{i}.png"))
        assert cv2.imwrite(views[-1], view.image)
    first = shot.views[0]
    assert first.card_mask is not None
    cv2.imwrite(str(tmp_path / "wound.png"), first.wound_mask.astype(np.uint8) * 255)
    cv2.imwrite(str(tmp_path / "card.png"), first.card_mask.astype(np.uint8) * 255)
    (tmp_path / "rig.json").write_text(json.dumps(CrossRig().rig_json()))
    common = [
        *views,
        "--rig", str(tmp_path / "rig.json"), "--distance-mm", str(shot.distance_mm),
        "--mask", str(tmp_path / "wound.png"), "--out-image", str(tmp_path / "r.png"),
    ]  # fmt: skip
    # Refused before any measuring: missing, unreadable, wrong size.
    (tmp_path / "junk.png").write_bytes(b"not a png")
    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((10, 12), np.uint8))
    for bad, message in [
        (tmp_path / "none.png", "cannot read card mask"),
        (tmp_path / "junk.png", "cannot read card mask"),
        (small, "is 12x10, the first photo"),
    ]:
        proc = run_telemed(
            "wound", "report", *common, "--out-json", str(tmp_path / "x.json"),
            "--card-mask", str(bad),
        )  # fmt: skip
        assert proc.returncode == 1 and message in proc.stderr, proc.stderr
        assert len(proc.stderr.strip().splitlines()) == 1
        assert not (tmp_path / "x.json").exists()
    out, card = tmp_path / "r.json", tmp_path / "card.png"
    proc = run_telemed("wound", "report", *common, "--out-json", str(out), "--card-mask", str(card))
    assert proc.returncode == 0, proc.stderr
    reference = json.loads(out.read_text())["colour_reference"]
    assert reference["reference"] == "card" and reference["target_bgr"] == list(CARD_BGR)
    # Without the option the same photographs fall back to the far skin.
    proc = run_telemed("wound", "report", *common, "--out-json", str(out))
    assert proc.returncode == 0, proc.stderr
    assert json.loads(out.read_text())["colour_reference"]["reference"] == "far-skin"
