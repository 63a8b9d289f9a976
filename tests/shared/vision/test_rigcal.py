"""The rig calibration procedure end to end, on rendered captures: `telemed sim
rig-captures` -> `telemed vision rig-calibrate` -> RIG.json -> `telemed vision measure`."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.sim.cross import CrossRig
from shared.sim.scene import Patient, capture
from shared.vision.rig import Rig, measure
from tests.conftest import run_telemed


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict]:
    root = tmp_path_factory.mktemp("rigcal")
    made = run_telemed("sim", "rig-captures", str(root / "poses"), "--seed", "4")
    assert made.returncode == 0, made.stderr
    rig_path = root / "RIG.json"
    proc = run_telemed(
        "vision", "rig-calibrate", str(root / "poses"),
        "--board", "charuco:10x7", "--square-mm", "40", "--out", str(rig_path),
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    return rig_path, json.loads(proc.stdout)


def test_geometry_recovered(calibrated: tuple[Path, dict]) -> None:
    rig_path, report = calibrated
    assert report["poses_used"] == 9 and len(report["depths_mm"]) == 3
    assert max(report["stereo_rms_px"]) < 0.5 and report["beam_residual_mm"] < 0.5
    got, truth = Rig.load(rig_path), Rig.from_json(CrossRig().rig_json())

    def centres(rig: Rig) -> np.ndarray:
        return np.array([-c.rotation.T @ c.translation for c in rig.cameras])

    a, b = centres(got), centres(truth)
    # Frame-free checks: camera-to-camera distances and each centre's offset from the beam.
    da = np.linalg.norm(a[:, None] - a[None], axis=-1)
    db = np.linalg.norm(b[:, None] - b[None], axis=-1)
    assert np.max(np.abs(da - db)) < 1.5  # mm, baselines of 141-200 mm
    for rig, c in ((got, a), (truth, b)):
        rel = c - rig.laser_origin
        off = rel - np.outer(rel @ rig.laser_direction, rig.laser_direction)
        np.testing.assert_allclose(np.linalg.norm(off, axis=1), 100.0, atol=1.5)
    assert got.error_model is not None and got.error_model.captures == 3


@pytest.mark.parametrize("shape", ["plane", "cylinder"])
def test_calibrated_rig_measures_the_patient(calibrated: tuple[Path, dict], shape: str) -> None:
    rig = Rig.load(calibrated[0])
    shot = capture(Patient(shape=shape, distance_mm=1000.0, tilt_deg=(4.0, 6.0)), seed=11)  # type: ignore[arg-type]
    result = measure(rig, [v.image for v in shot.views])
    assert result.method == "calibrated"
    assert abs(result.distance_mm - shot.distance_mm) < 2.0


def test_bad_procedure_input(tmp_path: Path, calibrated: tuple[Path, dict]) -> None:
    out = tmp_path / "RIG.json"
    args = ["--board", "charuco:10x7", "--square-mm", "40", "--out", str(out)]
    missing = run_telemed("vision", "rig-calibrate", str(tmp_path / "nope"), *args)
    assert missing.returncode == 1 and "not a directory" in missing.stderr
    empty = run_telemed("vision", "rig-calibrate", str(tmp_path), *args)
    assert empty.returncode == 1 and "no pose folders" in empty.stderr
    # Two poses with spot images showing no laser.
    for k in range(2):
        pose = tmp_path / f"pose-{k}"
        pose.mkdir()
        for i in (1, 2):
            cv2.imwrite(str(pose / f"board-{i}.png"), np.full((120, 160), 200, np.uint8))
            cv2.imwrite(str(pose / f"spot-{i}.png"), np.full((120, 160, 3), 20, np.uint8))
    blank = run_telemed("vision", "rig-calibrate", str(tmp_path), *args)
    assert blank.returncode == 1 and "saw the board in 0 poses" in blank.stderr
    assert len(blank.stderr.strip().splitlines()) == 1 and not out.exists()
