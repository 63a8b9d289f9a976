"""Camera calibration (seed section 3.2): pinhole model with lens distortion, via OpenCV.

Conventions (OpenCV's): pixel coordinates (x, y) with the origin at the centre of the top-left
pixel; ``camera_matrix`` K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] in pixels; distortion
``[k1, k2, p1, p2, k3]``; extrinsics (R, t) take world (board or rig) coordinates into camera
coordinates, ``x_cam = R x_world + t``, millimetres. Board points lie on z = 0, row-major with
x along the columns, spaced ``square_mm``.

Corner refinement follows OpenCV's own calibration test: ``cornerSubPix`` with a 5x5 window,
30 iterations or 0.1 px.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.errors import InputError

SUBPIX_WINDOW = (5, 5)
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 0.1)
MIN_VIEWS = 3
#: Iterate undistortion to convergence (OpenCV's default stops after 5 fixed iterations).
UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
BOARD_KINDS = ("chessboard", "circles", "acircles", "charuco")
#: ChArUco boards: marker side / square side, and the ArUco dictionary.
CHARUCO_MARKER_RATIO = 0.75
CHARUCO_DICTIONARY = cv2.aruco.DICT_4X4_100
#: Fewest ChArUco corners that make a usable view (partial views are ChArUco's point).
CHARUCO_MIN_CORNERS = 8


class CalibrationError(InputError):
    """Calibration cannot proceed (bad board spec, unreadable image, too few views...)."""


@dataclass(frozen=True)
class Board:
    """A planar target: ``kind`` and its grid ``cols`` x ``rows``.

    For ``chessboard``, ``circles`` and ``acircles`` the grid counts inner corners (or
    circles), OpenCV's ``patternSize``. For ``charuco`` it counts *squares*, as OpenCV's
    ``CharucoBoard`` does (inner corners: ``(cols-1) x (rows-1)``); markers are
    :data:`CHARUCO_MARKER_RATIO` of a square, from ``DICT_4X4_100``. ChArUco corners are
    identified, so a view that shows only part of the board still counts.
    """

    kind: str
    cols: int
    rows: int

    @classmethod
    def parse(cls, spec: str) -> Board:
        """Read ``KIND:COLSxROWS``, e.g. ``chessboard:9x6`` (inner corners, OpenCV's
        ``patternSize``)."""
        m = re.fullmatch(r"(\w+):(\d+)x(\d+)", spec.strip())
        if not m or m.group(1) not in BOARD_KINDS:
            raise CalibrationError(
                f"board {spec!r} is not KIND:COLSxROWS with KIND one of {', '.join(BOARD_KINDS)}"
            )
        cols, rows = int(m.group(2)), int(m.group(3))
        if not (2 <= cols <= 100 and 2 <= rows <= 100):
            raise CalibrationError(f"board {spec!r}: columns and rows must be 2..100")
        return cls(m.group(1), cols, rows)

    @property
    def size(self) -> tuple[int, int]:
        return (self.cols, self.rows)

    def charuco(self, square_mm: float) -> Any:
        """The OpenCV ``CharucoBoard`` (mm units) of a ``charuco`` board."""
        if self.kind != "charuco":
            raise CalibrationError(f"a {self.kind} board is not a ChArUco board")
        if not square_mm > 0:
            raise CalibrationError("the square size must be positive (mm)")
        dictionary = cv2.aruco.getPredefinedDictionary(CHARUCO_DICTIONARY)
        return cv2.aruco.CharucoBoard(
            self.size, square_mm, CHARUCO_MARKER_RATIO * square_mm, dictionary
        )

    def object_points(self, square_mm: float) -> NDArray[np.float32]:
        """(N, 3) float32 board coordinates of every point, mm, z = 0 (row-major; for
        ChArUco, the inner corners by id, from the board's outer corner)."""
        if not square_mm > 0:
            raise CalibrationError("the square size must be positive (mm)")
        if self.kind == "charuco":
            return np.asarray(self.charuco(square_mm).getChessboardCorners(), np.float32)
        pts = np.zeros((self.cols * self.rows, 3), np.float32)
        grid = np.indices(self.size).T.reshape(-1, 2).astype(np.float32)
        if self.kind == "acircles":  # asymmetric grid: odd rows shifted by half a pitch
            grid[:, 0] = grid[:, 0] * 2 + (grid[:, 1] % 2)
        pts[:, :2] = grid * square_mm
        return pts


def detect_points(
    gray: NDArray[np.uint8], board: Board, square_mm: float
) -> tuple[NDArray[np.float32], NDArray[np.float32]] | None:
    """The board's points found in a gray image: (object (N, 3) mm, image (N, 2) px), or
    None when the board is not found (for ChArUco: fewer than
    :data:`CHARUCO_MIN_CORNERS` corners)."""
    if board.kind == "charuco":
        detector = cv2.aruco.CharucoDetector(board.charuco(square_mm))
        corners, ids, _, _ = detector.detectBoard(gray)
        if ids is None or len(ids) < CHARUCO_MIN_CORNERS:
            return None
        obj = board.object_points(square_mm)[np.asarray(ids, dtype=np.intp).ravel()]
        return obj, np.asarray(corners, np.float32).reshape(-1, 2)
    found = detect(gray, board)
    return None if found is None else (board.object_points(square_mm), found)


def common_points(
    *found: tuple[NDArray[np.float32], NDArray[np.float32]] | None,
) -> tuple[NDArray[np.float32], ...] | None:
    """The board points seen in every one of several views: (object (N, 3), image (N, 2)
    of view 1, image of view 2, ...), or None when a view lacks the board or fewer than
    :data:`CHARUCO_MIN_CORNERS` points are shared."""
    if any(f is None for f in found):
        return None
    views = [f for f in found if f is not None]
    keys = [{tuple(p.tolist()): i for i, p in enumerate(obj)} for obj, _ in views]
    shared = [k for k in keys[0] if all(k in other for other in keys[1:])]
    if len(shared) < min(CHARUCO_MIN_CORNERS, len(keys[0])):
        return None
    obj = np.asarray(shared, np.float32).reshape(-1, 3)
    images = [img[[k[p] for p in shared]] for (_, img), k in zip(views, keys, strict=True)]
    return (obj, *images)


def detect(gray: NDArray[np.uint8], board: Board) -> NDArray[np.float32] | None:
    """A full grid's points in a gray image, (N, 2) float32 pixels, or None when not found
    (chessboard and circle grids; ChArUco views go through :func:`detect_points`)."""
    if board.kind == "charuco":
        raise CalibrationError("ChArUco views may be partial: use detect_points")
    if board.kind == "chessboard":
        found, corners = cv2.findChessboardCorners(gray, board.size)
        if not found:
            return None
        cv2.cornerSubPix(gray, corners, SUBPIX_WINDOW, (-1, -1), SUBPIX_CRITERIA)
    else:
        flag = (
            cv2.CALIB_CB_SYMMETRIC_GRID if board.kind == "circles" else cv2.CALIB_CB_ASYMMETRIC_GRID
        )
        found, corners = cv2.findCirclesGrid(gray, board.size, flags=flag)
        if not found:
            return None
    return np.asarray(corners, dtype=np.float32).reshape(-1, 2)


def read_gray(path: str | Path) -> NDArray[np.uint8]:
    """Read an image as 8-bit gray; a missing or undecodable file is a CalibrationError."""
    data = np.fromfile(str(path), dtype=np.uint8) if Path(path).is_file() else None
    if data is None:
        raise CalibrationError(f"cannot read image {path}: no such file")
    img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationError(f"cannot decode image {path}: not a supported image format")
    return np.asarray(img, dtype=np.uint8)


@dataclass(frozen=True)
class CameraCalibration:
    """Intrinsics, distortion and per-view results of one camera.

    Attributes
    ----------
    camera_matrix : (3, 3) ndarray of float64
        K, pixels.
    dist_coeffs : (5,) ndarray of float64
        k1, k2, p1, p2, k3.
    image_size : (int, int)
        (width, height), pixels.
    rms_px : float
        Root-mean-square reprojection error over all points, pixels.
    per_view_rms_px : tuple of float
        The same for each used view.
    rotations, translations : tuple of (3, 3) and (3,) ndarrays
        Each view's extrinsics (board to camera), mm.
    views : tuple of str
        Names of the views used.
    """

    camera_matrix: NDArray[np.float64]
    dist_coeffs: NDArray[np.float64]
    image_size: tuple[int, int]
    rms_px: float
    per_view_rms_px: tuple[float, ...]
    rotations: tuple[NDArray[np.float64], ...]
    translations: tuple[NDArray[np.float64], ...]
    views: tuple[str, ...]

    @classmethod
    def from_json(cls, data: Any) -> CameraCalibration:
        """Read :meth:`to_json`'s output back (per-view poses are not stored)."""
        k = np.asarray(data["camera_matrix"], np.float64)
        dist = np.asarray(data["dist_coeffs"], np.float64).ravel()
        size = tuple(int(v) for v in data["image_size"])
        if k.shape != (3, 3) or dist.shape != (5,) or len(size) != 2:
            raise ValueError("camera_matrix must be 3x3, dist_coeffs 5 numbers, image_size 2")
        errors = data.get("per_view_errors_px", [])
        return cls(
            camera_matrix=k,
            dist_coeffs=dist,
            image_size=(size[0], size[1]),
            rms_px=float(data.get("rms_px", 0.0)),
            per_view_rms_px=tuple(float(e["rms_px"]) for e in errors),
            rotations=(),
            translations=(),
            views=tuple(str(e["view"]) for e in errors),
        )

    def to_json(self) -> dict[str, Any]:
        """The contract's JSON: nested 3x3 ``camera_matrix``, flat ``dist_coeffs``."""
        return {
            "rms_px": self.rms_px,
            "camera_matrix": self.camera_matrix.tolist(),
            "dist_coeffs": self.dist_coeffs.ravel().tolist(),
            "image_size": list(self.image_size),
            "per_view_errors_px": [
                {"view": v, "rms_px": e}
                for v, e in zip(self.views, self.per_view_rms_px, strict=True)
            ],
        }


def calibrate_points(
    object_points: Sequence[ArrayLike],
    image_points: Sequence[ArrayLike],
    image_size: tuple[int, int],
    views: Sequence[str] | None = None,
    flags: int = 0,
) -> CameraCalibration:
    """Calibrate from point correspondences.

    Parameters
    ----------
    object_points : sequence of (N, 3) array_like
        Board points per view, mm.
    image_points : sequence of (N, 2) array_like
        Their pixels per view.
    image_size : (int, int)
        (width, height).
    views : sequence of str, optional
        Names for the per-view errors.
    flags : int
        OpenCV ``CALIB_*`` flags (0: all five distortion terms, free aspect ratio).
    """
    if len(object_points) != len(image_points):
        raise CalibrationError("object and image points must have one entry per view")
    if len(object_points) < MIN_VIEWS:
        raise CalibrationError(
            f"need at least {MIN_VIEWS} views with the board found, got {len(object_points)}"
        )
    obj = [np.asarray(o, np.float32).reshape(-1, 3) for o in object_points]
    img = [np.asarray(i, np.float32).reshape(-1, 2) for i in image_points]
    rms, k, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, image_size, None, None, flags=flags)
    per_view = []
    for o, i, r, t in zip(obj, img, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, r, t, k, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - i) ** 2, axis=1)))))
    return CameraCalibration(
        camera_matrix=np.asarray(k, np.float64),
        dist_coeffs=np.asarray(dist, np.float64).ravel()[:5],
        image_size=(int(image_size[0]), int(image_size[1])),
        rms_px=float(rms),
        per_view_rms_px=tuple(per_view),
        rotations=tuple(np.asarray(cv2.Rodrigues(r)[0], np.float64) for r in rvecs),
        translations=tuple(np.asarray(t, np.float64).ravel() for t in tvecs),
        views=tuple(views) if views is not None else tuple(f"view-{i}" for i in range(len(obj))),
    )


def calibrate_images(
    paths: Sequence[str | Path], board: Board, square_mm: float
) -> CameraCalibration:
    """Find the board in each image and calibrate; images without the board are skipped."""
    obj, img, names = [], [], []
    size: tuple[int, int] | None = None
    board.object_points(square_mm)  # refuses a bad square size before any image is read
    for path in paths:
        gray = read_gray(path)
        h, w = gray.shape
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise CalibrationError(f"{path} is {w}x{h}, the others {size[0]}x{size[1]}")
        found = detect_points(gray, board, square_mm)
        if found is not None:
            obj.append(found[0])
            img.append(found[1])
            names.append(Path(path).name)
    if size is None:
        raise CalibrationError("no images given")
    if len(obj) < MIN_VIEWS:
        raise CalibrationError(
            f"the {board.kind} {board.cols}x{board.rows} was found in {len(obj)} of "
            f"{len(paths)} images; need at least {MIN_VIEWS} (check --board)"
        )
    return calibrate_points(obj, img, size, names)


def pixel_rays(
    camera_matrix: ArrayLike, dist_coeffs: ArrayLike, rotation: ArrayLike, pixels: ArrayLike
) -> NDArray[np.float64]:
    """Unit world directions (N, 3) of the rays through (N, 2) distorted pixels.

    Undistortion is iterated to convergence (:data:`UNDISTORT_CRITERIA`); ``rotation`` is
    the camera's R (world to camera), so directions come out in the world frame.
    """
    k = np.asarray(camera_matrix, np.float64).reshape(3, 3)
    d = np.asarray(dist_coeffs, np.float64).ravel()
    r = np.asarray(rotation, np.float64).reshape(3, 3)
    uv = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
    xn = cv2.undistortPoints(uv, k, d, criteria=UNDISTORT_CRITERIA).reshape(-1, 2)
    cam = np.concatenate([xn, np.ones((len(xn), 1))], axis=1) @ r  # R^T applied to each row
    return np.asarray(cam / np.linalg.norm(cam, axis=1, keepdims=True), np.float64)


def pixel_ray(
    camera_matrix: ArrayLike,
    dist_coeffs: ArrayLike,
    rotation: ArrayLike,
    translation: ArrayLike,
    pixel: ArrayLike,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The world ray seen by a pixel: (camera centre, unit direction), world frame, mm.

    ``pixel`` is (x, y) in the distorted image, e.g. the laser spot's sub-pixel centroid.
    """
    r = np.asarray(rotation, np.float64).reshape(3, 3)
    t = np.asarray(translation, np.float64).reshape(3)
    direction = pixel_rays(camera_matrix, dist_coeffs, r, pixel)[0]
    return -r.T @ t, direction


@dataclass(frozen=True)
class StereoCalibration:
    """Two calibrated cameras and the pose of the right one relative to the left.

    ``rotation`` and ``translation`` take left-camera coordinates into right-camera
    coordinates (``x_R = R x_L + T``, mm), as ``cv2.stereoCalibrate`` returns them.
    """

    left: CameraCalibration
    right: CameraCalibration
    rotation: NDArray[np.float64]
    translation: NDArray[np.float64]
    rms_px: float

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.translation))

    def to_json(self) -> dict[str, Any]:
        return {
            "left": self.left.to_json(),
            "right": self.right.to_json(),
            "R": self.rotation.tolist(),
            "T": self.translation.ravel().tolist(),
            "baseline_mm": self.baseline_mm,
            "rms_px": self.rms_px,
        }


def stereo_calibrate_points(
    object_points: Sequence[ArrayLike],
    left_points: Sequence[ArrayLike],
    right_points: Sequence[ArrayLike],
    image_size: tuple[int, int],
    views: Sequence[str] | None = None,
) -> StereoCalibration:
    """Calibrate each camera, then their relative pose with the intrinsics held fixed."""
    if not len(object_points) == len(left_points) == len(right_points):
        raise CalibrationError("stereo views need the board in both images of every pair")
    left = calibrate_points(object_points, left_points, image_size, views)
    right = calibrate_points(object_points, right_points, image_size, views)
    obj = [np.asarray(o, np.float32).reshape(-1, 3) for o in object_points]
    lp = [np.asarray(p, np.float32).reshape(-1, 2) for p in left_points]
    rp = [np.asarray(p, np.float32).reshape(-1, 2) for p in right_points]
    rms, *_, rotation, translation, _e, _f = cv2.stereoCalibrate(
        obj,
        lp,
        rp,
        left.camera_matrix,
        left.dist_coeffs,
        right.camera_matrix,
        right.dist_coeffs,
        image_size,
        flags=cv2.CALIB_FIX_INTRINSIC,
    )
    return StereoCalibration(
        left,
        right,
        np.asarray(rotation, np.float64),
        np.asarray(translation, np.float64).ravel(),
        float(rms),
    )


def stereo_calibrate_images(
    left_paths: Sequence[str | Path],
    right_paths: Sequence[str | Path],
    board: Board,
    square_mm: float,
) -> StereoCalibration:
    """Pair the views in order; pairs where either image lacks the board are skipped."""
    if len(left_paths) != len(right_paths):
        raise CalibrationError(
            f"{len(left_paths)} left and {len(right_paths)} right images: they must pair up"
        )
    board.object_points(square_mm)  # refuses a bad square size before any image is read
    obj, lp, rp, names = [], [], [], []
    size: tuple[int, int] | None = None
    for lpath, rpath in zip(left_paths, right_paths, strict=True):
        lg, rg = read_gray(lpath), read_gray(rpath)
        for path, gray in ((lpath, lg), (rpath, rg)):
            shape = (gray.shape[1], gray.shape[0])
            if size is None:
                size = shape
            elif size != shape:
                raise CalibrationError(
                    f"{path} is {shape[0]}x{shape[1]}, the others {size[0]}x{size[1]}"
                )
        shared = common_points(
            detect_points(lg, board, square_mm), detect_points(rg, board, square_mm)
        )
        if shared is not None:
            obj.append(shared[0])
            lp.append(shared[1])
            rp.append(shared[2])
            names.append(f"{Path(lpath).name}+{Path(rpath).name}")
    if size is None:
        raise CalibrationError("no images given")
    if len(obj) < MIN_VIEWS:
        raise CalibrationError(
            f"the board was found in both images of {len(obj)} pairs; need at least {MIN_VIEWS}"
        )
    return stereo_calibrate_points(obj, lp, rp, size, names)
