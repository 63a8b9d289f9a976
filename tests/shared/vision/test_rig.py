"""``telemed vision measure`` end to end on rendered views of a four-camera cross."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest

from shared.sim.cross import CrossRig
from shared.vision.rig import CONSISTENCY_P, ESTIMATORS, Rig, RigError, measure, measure_angles
from tests.conftest import run_telemed
from tests.shared.vision.test_laser import add_spot, skin


def rig_json() -> dict[str, Any]:
    return CrossRig().rig_json()


def render(rig: dict[str, Any], distance: float, seed: int) -> list[np.ndarray]:
    d = np.asarray(rig["laser"]["direction"], float)
    spot = distance * d / np.linalg.norm(d)
    rng = np.random.default_rng(seed)
    views = []
    for cam in rig["cameras"]:
        r, t = np.asarray(cam["R"]), np.asarray(cam["t"])
        k, dist = np.asarray(cam["camera_matrix"]), np.asarray(cam["dist_coeffs"])
        px = cv2.projectPoints(spot[None], cv2.Rodrigues(r)[0], t, k, dist)[0].reshape(2)
        img = add_spot(skin(rng, 480, 640), px[0], px[1], gain=45.0)
        views.append(np.rint(img).astype(np.uint8))
    return views


@pytest.mark.parametrize("distance", [600.0, 987.6, 1400.0])
def test_measure_recovers_the_distance(distance: float) -> None:
    rig = rig_json()
    m = measure(Rig.from_json(rig), render(rig, distance, int(distance)))
    assert abs(m.distance_mm - distance) < 0.01 * distance / 10  # < 1 mm per metre
    assert m.method == "propagated" and len(m.per_camera_mm) == 4  # no error model
    assert m.interval_mm[0] < m.distance_mm < m.interval_mm[1]
    assert m.interval_mm[0] < distance < m.interval_mm[1]
    assert m.estimator == "closest-approach" and not m.consistency["remeasure"]


@pytest.mark.parametrize("distance", [600.0, 1000.0, 1400.0])
def test_estimators_agree_on_clean_renders(distance: float) -> None:
    rig = rig_json()
    views = render(rig, distance, int(distance))
    got = {e: measure(Rig.from_json(rig), views, estimator=e) for e in ESTIMATORS}
    for e, m in got.items():
        assert abs(m.distance_mm - distance) < 2.0, e
        assert m.estimator == e and not m.consistency["remeasure"], m.consistency
    check = got["closest-approach"].consistency
    assert set(check["estimators_mm"]) == set(ESTIMATORS)
    assert check["estimator_spread_mm"] < 0.05  # they agree to well under a tenth of a mm
    assert check["rejected_cameras"] == [] and check["camera_chi2_p"] > CONSISTENCY_P


def test_consistency_check_fires_on_a_moved_camera() -> None:
    """Camera c1 turned 2 mrad after calibration (its RIG.json entry is stale): the cameras
    disagree, c1 is rejected, the others still give the distance; the estimators themselves
    barely separate (they see the same rays)."""
    truth = rig_json()
    stale = rig_json()
    r = np.asarray(stale["cameras"][0]["R"])
    stale["cameras"][0]["R"] = (cv2.Rodrigues(np.array([2e-3, 0.0, 0.0]))[0] @ r).tolist()
    views = render(truth, 1000.0, 3)
    clean = measure(Rig.from_json(truth), views)
    moved = measure(Rig.from_json(stale), views)
    plain_mean = float(np.mean(moved.per_camera_mm))
    assert not clean.consistency["remeasure"]
    assert moved.consistency["remeasure"] and moved.consistency["rejected_cameras"] == ["c1"]
    assert abs(moved.distance_mm - 1000.0) < abs(plain_mean - 1000.0)
    assert moved.consistency["camera_spread_mm"] > 3 * clean.consistency["camera_spread_mm"]
    spread = moved.consistency["estimator_spread_mm"]
    assert spread > 10 * clean.consistency["estimator_spread_mm"]


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return run_telemed("vision", "measure", *args)


def test_cli_contract_and_errors(tmp_path: Path) -> None:
    rig = rig_json()
    (tmp_path / "rig.json").write_text(json.dumps(rig))
    paths = []
    for i, img in enumerate(render(rig, 1000.0, 5)):
        paths.append(tmp_path / f"cam{i}.png")
        cv2.imwrite(str(paths[-1]), img)

    ok = run("--rig", str(tmp_path / "rig.json"), *map(str, paths), "--confidence", "0.95")
    assert ok.returncode == 0, ok.stderr
    out = json.loads(ok.stdout)
    assert set(out) >= {"distance_mm", "per_camera_mm", "interval_mm", "confidence", "method"}
    assert abs(out["distance_mm"] - 1000.0) < 1.0 and out["confidence"] == 0.95
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.rint(skin(np.random.default_rng(0), 480, 640)).astype(np.uint8))
    for args, message in (
        ([*map(str, paths[:3])], "the rig has 4 cameras, got 3 images"),
        ([*map(str, paths[:3]), str(blank)], "camera c4: no laser spot"),
        ([*map(str, paths[:3]), str(tmp_path / "nope.png")], "cannot read image"),
    ):
        bad = run("--rig", str(tmp_path / "rig.json"), *args)
        assert bad.returncode == 1 and message in bad.stderr, bad.stderr
        assert len(bad.stderr.strip().splitlines()) == 1
    ok = run("--rig", str(tmp_path / "rig.json"), *map(str, paths), "--estimator", "law-of-sines")
    assert ok.returncode == 0, ok.stderr
    out = json.loads(ok.stdout)
    assert out["estimator"] == "law-of-sines" and abs(out["distance_mm"] - 1000.0) < 1.0
    assert out["method"] == "propagated" and out["consistency"]["remeasure"] is False
    bad = run("--rig", str(tmp_path / "rig.json"), *map(str, paths), "--estimator", "median")
    assert bad.returncode != 0 and "unknown estimator 'median'" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
    bad = run("--rig", str(tmp_path / "rig.json"), *map(str, paths), "--method", "bayes")
    assert bad.returncode != 0 and "unknown interval method 'bayes'" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1
    (tmp_path / "bad.json").write_text('{"units": "mm", "laser": {"origin": [0, 0]}}')
    bad = run("--rig", str(tmp_path / "bad.json"), *map(str, paths))
    assert bad.returncode == 1 and "laser.origin" in bad.stderr


def test_rig_validation() -> None:
    rig = rig_json()
    rig["cameras"][0]["R"] = np.diag([1.0, 1.0, -1.0]).tolist()
    with pytest.raises(RigError, match="not a rotation"):
        Rig.from_json(rig)
    with pytest.raises(RigError, match="units"):
        Rig.from_json({**rig_json(), "units": "inch"})
    with pytest.raises(RigError, match="at least 2 cameras"):
        Rig.from_json({**rig_json(), "cameras": rig_json()["cameras"][:1]})
    with pytest.raises(RigError, match="unknown keys"):
        Rig.from_json({**rig_json(), "calibration_uncertainty": {"focal": 0.1}})
    with pytest.raises(RigError, match="principal_point_px must be >= 0"):
        Rig.from_json({**rig_json(), "calibration_uncertainty": {"principal_point_px": -1}})
    stated = Rig.from_json({**rig_json(), "calibration_uncertainty": {"rotation_rad": 2e-4}})
    assert stated.uncertainty is not None and stated.uncertainty.rotation_rad == 2e-4


def true_angles_deg(rig: Rig, distance: float) -> list[tuple[float, float]]:
    """Each camera's line of sight to the spot as eq. (8) angles (theta, phi), degrees."""
    spot = rig.laser_origin + distance * rig.laser_direction
    out = []
    for cam in rig.cameras:
        d = spot - (-cam.rotation.T @ cam.translation)
        d /= np.linalg.norm(d)
        out.append((float(np.degrees(np.arctan2(d[1], d[0]))), float(np.degrees(np.arcsin(d[2])))))
    return out


@pytest.mark.parametrize("distance", [600.0, 1000.0, 1400.0])
def test_pan_tilt_angles_give_the_distance(distance: float) -> None:
    rig = Rig.from_json(rig_json())
    angles = [(np.radians(t), np.radians(p)) for t, p in true_angles_deg(rig, distance)]
    m = measure_angles(rig, angles)
    assert m.distance_mm == pytest.approx(distance, abs=1e-6)
    assert m.spots_px == ()


def test_pan_tilt_cli(tmp_path: Path) -> None:
    (tmp_path / "rig.json").write_text(json.dumps(rig_json()))
    rig = Rig.from_json(rig_json())
    spec = ";".join(f"{t!r},{p!r}" for t, p in true_angles_deg(rig, 800.0))
    ok = run("--rig", str(tmp_path / "rig.json"), "--angles-deg", spec)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["distance_mm"] == pytest.approx(800.0, abs=1e-6)
    for bad_spec, message in (("1,2;3", "one finite THETA,PHI pair"), ("a,b", "not THETA,PHI")):
        bad = run("--rig", str(tmp_path / "rig.json"), "--angles-deg", bad_spec)
        assert bad.returncode == 1 and message in bad.stderr
    short = run("--rig", str(tmp_path / "rig.json"), "--angles-deg", "0,80;10,80")
    assert short.returncode == 1 and "got 2 angles" in short.stderr
    neither = run("--rig", str(tmp_path / "rig.json"))
    assert neither.returncode == 1 and "one image per camera" in neither.stderr
