"""Calibration against OpenCV's own sample views and against synthetic known cameras."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.vision.calibration import (
    Board,
    CalibrationError,
    calibrate_images,
    calibrate_points,
    pixel_ray,
    read_gray,
)
from shared.vision.distance import closest_approach
from shared.vision.target import chessboard_svg
from tests.conftest import run_telemed

DATA = Path(__file__).resolve().parents[4] / "shared" / "data" / "calib"
SAMPLES = sorted(DATA.glob("left*.jpg"))
needs_samples = pytest.mark.skipif(
    len(SAMPLES) != 13, reason="OpenCV sample views (../shared/data/calib) not present"
)


@needs_samples
def test_opencv_sample_views_match_the_reference() -> None:
    cal = calibrate_images(SAMPLES, Board.parse("chessboard:9x6"), 25.0)
    assert len(cal.views) == 13
    assert abs(cal.rms_px - 0.1963) <= 0.005  # OpenCV's test: 0.196335
    assert abs(cal.camera_matrix[0, 0] - 532.8) <= 0.5
    assert abs(cal.camera_matrix[1, 1] - 532.9) <= 0.5
    assert np.allclose(cal.dist_coeffs[:2], [-0.28133, 0.029113], atol=0.01)
    assert all(e < 0.5 for e in cal.per_view_rms_px)


def synthetic_views(
    rng: np.random.Generator, noise_px: float
) -> tuple[list[np.ndarray], list[np.ndarray], np.ndarray, np.ndarray]:
    k = np.array([[800.0, 0, 652.3], [0, 801.5, 481.7], [0, 0, 1]])
    dist = np.array([-0.21, 0.08, 0.0007, -0.0004, -0.01])
    pts = Board.parse("chessboard:9x6").object_points(20.0)
    obj, img = [], []
    for _ in range(20):  # tilted views filling the frame, as a careful calibration would
        rvec = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.8, 0.8), rng.uniform(-0.3, 0.3)])
        tvec = np.array([rng.uniform(-140, -20), rng.uniform(-90, -10), rng.uniform(220, 380)])
        proj, _ = cv2.projectPoints(pts, rvec, tvec, k, dist)
        obj.append(pts)
        img.append(proj.reshape(-1, 2) + noise_px * rng.standard_normal((len(pts), 2)))
    return obj, img, k, dist


def test_synthetic_camera_focal_within_a_tenth_of_a_percent() -> None:
    obj, img, k, _ = synthetic_views(np.random.default_rng(5), noise_px=0.1)
    cal = calibrate_points(obj, img, (1280, 960))
    assert abs(cal.camera_matrix[0, 0] / k[0, 0] - 1) < 1e-3
    assert abs(cal.camera_matrix[1, 1] / k[1, 1] - 1) < 1e-3
    assert 0.05 < cal.rms_px < 0.2  # about the injected noise


def test_pixel_ray_passes_through_the_world_point() -> None:
    obj, img, k, dist = synthetic_views(np.random.default_rng(9), noise_px=0.0)
    rvec = np.array([0.1, -0.2, 0.05])
    r = cv2.Rodrigues(rvec)[0]
    t = np.array([30.0, -10.0, 500.0])
    world = np.array([[12.0, 34.0, 5.0]])
    px = cv2.projectPoints(world, rvec, t, k, dist)[0].reshape(2)
    centre, direction = pixel_ray(k, dist, r, t, px)
    assert np.allclose(centre, -r.T @ t)
    v = world[0] - centre
    assert np.linalg.norm(np.cross(v / np.linalg.norm(v), direction)) < 1e-6
    # The ray meets a "laser" through the world point at the right distance along it.
    laser_dir = world[0] / np.linalg.norm(world[0])
    assert closest_approach(centre, direction, laser_dir) == pytest.approx(
        np.linalg.norm(world[0]), rel=1e-6
    )


def test_bad_inputs(tmp_path: Path) -> None:
    for spec in ("chess:9x6", "chessboard:9", "chessboard:1x6"):
        with pytest.raises(CalibrationError):
            Board.parse(spec)
    with pytest.raises(CalibrationError, match="no such file"):
        read_gray(tmp_path / "missing.png")
    junk = tmp_path / "junk.png"
    junk.write_bytes(b"\x89PNG not really")
    with pytest.raises(CalibrationError, match="cannot decode"):
        read_gray(junk)
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((120, 160), 128, np.uint8))
    with pytest.raises(CalibrationError, match="found in 0 of 3"):
        calibrate_images([blank] * 3, Board.parse("chessboard:9x6"), 25.0)
    with pytest.raises(CalibrationError, match="at least 3 views"):
        calibrate_points([], [], (640, 480))


def test_printable_target_is_at_exact_millimetres() -> None:
    svg = chessboard_svg(Board.parse("chessboard:9x6"), 25.0)
    assert 'width="270mm" height="195mm"' in svg  # 10x7 squares + 2 x 10 mm margins
    assert svg.count("<rect ") == 1 + 35  # background + half of 70 squares


@needs_samples
def test_cli_contract(tmp_path: Path) -> None:
    out = tmp_path / "cal.json"
    proc = run_telemed(
        "vision",
        "calibrate",
        *map(str, SAMPLES),
        "--board",
        "chessboard:9x6",
        "--square-mm",
        "25",
        "--out",
        str(out),
    )
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert json.loads(out.read_text()) == report
    assert set(report) >= {
        "rms_px",
        "camera_matrix",
        "dist_coeffs",
        "image_size",
        "per_view_errors_px",
    }
    assert np.asarray(report["camera_matrix"]).shape == (3, 3)
    assert len(report["dist_coeffs"]) == 5 and report["image_size"] == [640, 480]
    bad = run_telemed(
        "vision", "calibrate", str(SAMPLES[0]), "--board", "chessboard:9x6", "--square-mm", "25"
    )
    assert bad.returncode == 1
    assert bad.stderr.strip() == (
        "telemed: error: the chessboard 9x6 was found in 1 of 1 "
        "images; need at least 3 (check --board)"
    )


def test_stereo_pair_recovers_the_baseline() -> None:
    from shared.vision.calibration import stereo_calibrate_points

    rng = np.random.default_rng(21)
    obj, left, k, dist = synthetic_views(rng, noise_px=0.05)
    r_lr = cv2.Rodrigues(np.array([0.0, -0.05, 0.01]))[0]
    t_lr = np.array([-120.0, 1.5, 2.0])  # right camera 120 mm to the left's +x
    right = []
    pts = obj[0]
    for o, li in zip(obj, left, strict=True):
        ok, rvec, tvec = cv2.solvePnP(o, li, k, dist)
        assert ok
        r_l = cv2.Rodrigues(rvec)[0]
        r_r, t_r = r_lr @ r_l, r_lr @ tvec.ravel() + t_lr
        proj, _ = cv2.projectPoints(pts, cv2.Rodrigues(r_r)[0], t_r, k, dist)
        right.append(proj.reshape(-1, 2) + 0.05 * rng.standard_normal((len(pts), 2)))
    st = stereo_calibrate_points(obj, left, right, (1280, 960))
    assert st.baseline_mm == pytest.approx(np.linalg.norm(t_lr), rel=2e-3)
    assert np.allclose(st.rotation, r_lr, atol=2e-3)
    report = st.to_json()
    assert set(report) == {"left", "right", "R", "T", "baseline_mm", "rms_px"}
