"""Calibration on views rendered with known intrinsics and distortion (ray-cast boards)."""

from __future__ import annotations

import numpy as np

from shared.sim.boards import board_views
from shared.vision.calibration import Board, calibrate_points, detect

K = np.array([[820.0, 0.0, 330.5], [0.0, 815.0, 238.2], [0.0, 0.0, 1.0]])
DIST = np.array([-0.21, 0.08, 0.0012, -0.0008, -0.01])


def test_focal_length_recovered_within_a_tenth_of_a_percent() -> None:
    board = Board.parse("chessboard:9x6")
    views = board_views(K, DIST, (640, 480), board, 25.0, count=16, seed=2)
    found = [(v, detect(v.image, board)) for v in views]
    used = [(v, pts) for v, pts in found if pts is not None]
    assert len(used) >= 10
    cal = calibrate_points(
        [board.object_points(25.0)] * len(used), [pts for _, pts in used], (640, 480)
    )
    assert abs(cal.camera_matrix[0, 0] / K[0, 0] - 1) < 1e-3
    assert abs(cal.camera_matrix[1, 1] / K[1, 1] - 1) < 1e-3
    assert np.allclose(cal.camera_matrix[:2, 2], K[:2, 2], atol=1.5)
    # The recovered lens maps points like the true one (k2/k3 trade off; the mapping not).
    rng = np.random.default_rng(0)
    pts = np.column_stack([rng.uniform(-0.35, 0.35, (200, 2)), np.ones(200)])
    import cv2

    zero = np.zeros(3)
    truth = cv2.projectPoints(pts, zero, zero, K, DIST)[0]
    got = cv2.projectPoints(pts, zero, zero, cal.camera_matrix, cal.dist_coeffs)[0]
    assert np.max(np.linalg.norm(truth - got, axis=-1)) < 0.5
    # The board poses come back too.
    for (view, _), r, t in zip(used, cal.rotations, cal.translations, strict=True):
        assert np.linalg.norm(t - view.translation) < 2.0  # mm, at 400-650 mm
        assert np.degrees(np.arccos(np.clip((np.trace(r.T @ view.rotation) - 1) / 2, -1, 1))) < 0.2
