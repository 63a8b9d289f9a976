"""Rendered calibration views: a printed chessboard seen by a camera of known intrinsics,
distortion and pose (the ground truth for calibration tests and the rig's procedure)."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.sim.cross import look_at
from shared.sim.render import Camera, Plane, chessboard_texture, render, to_uint8
from shared.vision.calibration import Board

F64 = NDArray[np.float64]


@dataclass
class BoardView:
    """A rendered view and the board pose that made it (board to camera, mm)."""

    image: NDArray[np.uint8]
    rotation: F64
    translation: F64


BOARD_PLANE = Plane(np.zeros(3), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))


def board_views(
    camera_matrix: F64,
    dist_coeffs: F64,
    size: tuple[int, int],
    board: Board,
    square_mm: float,
    count: int,
    seed: int = 0,
    distance_mm: tuple[float, float] = (400.0, 650.0),
    blur_px: float = 0.6,
    noise_levels: float = 1.0,
) -> list[BoardView]:
    """``count`` gray views of a chessboard from random poses (some may cut the board off).

    Poses: the camera on a sphere of radius ``distance_mm`` about the board centre, within
    about +-28 degrees of the normal, aimed near the centre, rolled up to +-17 degrees.
    Rendering: 3x3 samples per pixel, Gaussian lens blur ``blur_px``, sensor noise.
    """
    rng = np.random.default_rng(seed)
    texture = chessboard_texture(square_mm, board.cols, board.rows)
    centre = np.array([(board.cols - 1) / 2 * square_mm, (board.rows - 1) / 2 * square_mm, 0])
    views = []
    for _ in range(count):
        radius = rng.uniform(*distance_mm)
        az, el = rng.uniform(-0.5, 0.5), rng.uniform(-0.45, 0.45)
        pos = centre + radius * np.array(
            [np.sin(az) * np.cos(el), np.sin(el), -np.cos(az) * np.cos(el)]
        )
        aim = centre + np.array([rng.uniform(-90, 90), rng.uniform(-70, 70), 0.0])
        r, t = look_at(pos, aim)
        roll = cv2.Rodrigues(np.array([0.0, 0.0, rng.uniform(-0.3, 0.3)]))[0]
        cam = Camera(camera_matrix, dist_coeffs, roll @ r, roll @ t, size)
        shot = render(cam, BOARD_PLANE, texture, supersample=3, background=0.3)
        image = np.asarray(
            cv2.GaussianBlur(shot.image, (0, 0), blur_px) if blur_px > 0 else shot.image, np.float64
        )
        views.append(BoardView(to_uint8(image, rng, noise_levels), roll @ r, roll @ t))
    return views
