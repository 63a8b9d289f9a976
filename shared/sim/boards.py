"""Rendered calibration views: a printed chessboard seen by a camera of known intrinsics,
distortion and pose (the ground truth for calibration tests and the rig's procedure)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.sim.cross import CrossRig, look_at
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


@dataclass
class RigCapture:
    """One pose of the rig's calibration target: every camera's board image (normal
    exposure) and spot image (short exposure, laser on), and the true beam distance."""

    boards: list[NDArray[np.uint8]]
    spots: list[NDArray[np.uint8]]
    distance_mm: float


def _bilinear(image: NDArray[np.float32], x: F64, y: F64, outside: float) -> F64:
    """Bilinear samples of ``image`` at (x, y) pixels; ``outside`` beyond its edges."""
    h, w = image.shape
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    xi, yi = x0.astype(np.int64), y0.astype(np.int64)

    def at(dy: int, dx: int) -> F64:
        yy, xx = yi + dy, xi + dx
        ok = (xx >= 0) & (xx < w) & (yy >= 0) & (yy < h)
        return np.where(ok, image[np.clip(yy, 0, h - 1), np.clip(xx, 0, w - 1)], outside)

    top = at(0, 0) * (1 - fx) + at(0, 1) * fx
    bottom = at(1, 0) * (1 - fx) + at(1, 1) * fx
    return np.asarray(top * (1 - fy) + bottom * fy, np.float64)


def charuco_texture(
    board: Board, square_mm: float, px_per_mm: float = 8.0, disk_mm: float = 0.0
) -> Callable[[F64, F64], F64]:
    """A printed ChArUco board (OpenCV's own drawing), (u, v) mm from its outer corner,
    on white paper; with ``disk_mm`` > 0 a white disk of that radius at the centre, where
    the rig's laser is aimed (the spot then lands on white, never on a black square)."""
    w_mm, h_mm = board.cols * square_mm, board.rows * square_mm
    size = (round(w_mm * px_per_mm), round(h_mm * px_per_mm))
    art = board.charuco(square_mm).generateImage(size, marginSize=0, borderBits=1)
    sheet = np.where(art > 127, 0.92, 0.08).astype(np.float32)

    def texture(u: F64, v: F64) -> F64:
        val = _bilinear(sheet, u * px_per_mm - 0.5, v * px_per_mm - 0.5, 0.92)
        if disk_mm > 0:
            val = np.where(np.hypot(u - w_mm / 2, v - h_mm / 2) < disk_mm, 0.92, val)
        out = np.where((u < -20) | (v < -20) | (u > w_mm + 20) | (v > h_mm + 20), 0.3, val)
        return np.asarray(out, np.float64)

    return texture


def rig_captures(
    rig: CrossRig,
    board: Board,
    square_mm: float,
    depths_mm: tuple[float, ...] = (500.0, 750.0, 1000.0, 1250.0, 1500.0),
    per_depth: int = 4,
    seed: int = 0,
    spot_noise_levels: float = 1.5,
) -> list[RigCapture]:
    """The rig's calibration procedure, simulated: a ChArUco target held across the beam at
    each depth (``per_depth`` poses, tilted up to ~17 degrees, the beam on its central
    white disk)."""
    from shared.sim.scene import rig_cameras

    rng = np.random.default_rng(seed)
    texture = charuco_texture(board, square_mm, disk_mm=0.6 * square_mm)
    aim_u, aim_v = board.cols * square_mm / 2, board.rows * square_mm / 2
    cams = rig_cameras(rig)
    out = []
    for depth in depths_mm:
        for _ in range(per_depth):
            tilt = rng.uniform(-0.3, 0.3, 3) * np.array([1.0, 1.0, 0.5])
            rot = cv2.Rodrigues(tilt)[0]
            hit = (depth + rng.uniform(-10, 10)) * rig.beam  # where the beam meets the target
            origin = hit - rot @ np.array([aim_u, aim_v, 0.0])
            plane = Plane(origin, rot[:, 0], rot[:, 1])
            spot_uv = (aim_u, aim_v)
            boards, spots = [], []
            for cam in cams:
                shot = render(cam, plane, texture, supersample=2, background=0.25)
                boards.append(to_uint8(shot.image, rng, 1.0))

                def lit(u: F64, v: F64, spot_uv: tuple[float, float] = spot_uv) -> F64:
                    grey = 0.1 * texture(u, v)[:, None] * np.ones(3)
                    r2 = (u - spot_uv[0]) ** 2 + (v - spot_uv[1]) ** 2
                    glow = np.exp(-r2 / (2 * 2.0**2))[:, None] * np.array([0.03, 0.05, 0.85])
                    return np.asarray(np.clip(grey + glow, 0, 1) ** (1 / 2.2), np.float64)

                spot = render(cam, plane, lit, supersample=2, background=0.02)
                spots.append(to_uint8(spot.image, rng, spot_noise_levels))
            out.append(RigCapture(boards, spots, float(np.linalg.norm(hit))))
    return out
