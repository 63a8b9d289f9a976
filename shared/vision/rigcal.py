"""Calibrating the four-camera rig: extrinsics in the rig frame, the laser beam, and the
error model the ``calibrated`` tolerance interval uses.

The procedure (one target, several depths): a ChArUco (or chessboard) target with a white
disk at its centre is held across the beam at each depth, a few poses per depth. For each
pose every camera takes a normal exposure (the board) and a short one (the laser spot).

1. Intrinsics per camera: given (``telemed vision calibrate`` close up), or fitted from the
   board views of the procedure itself.
2. Each camera's pose relative to camera 1: ``cv2.stereoCalibrate`` with fixed
   intrinsics over the poses both see.
3. The beam: each pose's spot is the board plane (camera 1's pose of the board) met by
   every camera's ray through the spot's centroid, averaged; a 3-D line fitted through the
   spots of all depths (total least squares).
4. The rig frame: origin on the beam nearest the camera centres' centroid (the laser's
   mount is not visible; distances are measured from this point), z along the beam, y
   towards camera 1, x = y cross z. Camera extrinsics are re-expressed in it.
5. The error model: at each pose the true distance is where the beam meets the board plane;
   each camera's estimate is the beam point nearest its spot ray; their differences,
   grouped by depth, give each camera's bias and spread there
   (:class:`shared.vision.tolerance.ErrorModel`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.vision.calibration import (
    MIN_VIEWS,
    Board,
    CalibrationError,
    CameraCalibration,
    calibrate_points,
    common_points,
    detect_points,
    pixel_ray,
)
from shared.vision.distance import closest_approach
from shared.vision.laser import SpotDetector, SpotError
from shared.vision.tolerance import ErrorModel

F64 = NDArray[np.float64]
Image = NDArray[np.uint8]
#: Poses whose true distances differ by less than this belong to one depth.
DEPTH_GAP_MM = 50.0


@dataclass(frozen=True)
class PoseCapture:
    """One pose of the target: each camera's board image (gray) and spot image (BGR)."""

    boards: Sequence[Image]
    spots: Sequence[Image]


@dataclass(frozen=True)
class RigCalibration:
    """The result: RIG.json content plus the diagnostics of each step."""

    rig_json: dict[str, Any]
    stereo_rms_px: tuple[float, ...]
    beam_residual_mm: float
    poses_used: int
    depths_mm: tuple[float, ...]

    def report(self) -> dict[str, Any]:
        """Diagnostics as JSON (the CLI prints them)."""
        return {
            "poses_used": self.poses_used,
            "depths_mm": list(self.depths_mm),
            "stereo_rms_px": list(self.stereo_rms_px),
            "beam_residual_mm": self.beam_residual_mm,
            "error_model": self.rig_json.get("error_model"),
        }


def _gray(image: Image) -> Image:
    return image if image.ndim == 2 else np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY))


def _fit_line(points: F64) -> tuple[F64, F64, float]:
    """(centroid, unit direction, RMS distance of the points from the line)."""
    centre = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - centre)
    direction = vt[0]
    rel = points - centre
    off = rel - np.outer(rel @ direction, direction)
    return centre, direction, float(np.sqrt(np.mean(np.sum(off * off, axis=1))))


def _ray_plane(origin: F64, direction: F64, normal: F64, offset: float) -> F64:
    """Where ``origin + s direction`` meets the plane ``normal . x = offset``."""
    denom = float(direction @ normal)
    if abs(denom) < 1e-9:
        raise CalibrationError("a spot ray runs along the target plane")
    return np.asarray(origin + (offset - origin @ normal) / denom * direction, np.float64)


def calibrate_rig(
    poses: Sequence[PoseCapture],
    board: Board,
    square_mm: float,
    intrinsics: Sequence[CameraCalibration] | None = None,
    names: Sequence[str] | None = None,
    detector: SpotDetector | None = None,
) -> RigCalibration:
    """Run the procedure of the module docstring.

    Parameters
    ----------
    poses : sequence of PoseCapture
        At least :data:`MIN_VIEWS` poses per camera pair, over at least two depths.
    board : Board
        The target (``charuco:COLSxROWS`` recommended; its centre carries the laser disk).
    square_mm : float
        The target's square size.
    intrinsics : sequence of CameraCalibration, optional
        Per camera; fitted from the poses' board views when omitted.
    names : sequence of str, optional
        Camera names for RIG.json (default c1, c2, ...).

    Raises
    ------
    CalibrationError
        Too few poses or cameras, a board or spot not found, or geometry that does not fit.
    """
    detector = detector or SpotDetector()
    if not poses:
        raise CalibrationError("no calibration poses given")
    n_cam = len(poses[0].boards)
    if n_cam < 2 or any(len(p.boards) != n_cam or len(p.spots) != n_cam for p in poses):
        raise CalibrationError("every pose needs a board and a spot image from each camera")
    names = list(names or [f"c{i + 1}" for i in range(n_cam)])
    size = (poses[0].boards[0].shape[1], poses[0].boards[0].shape[0])
    found = [[detect_points(_gray(img), board, square_mm) for img in p.boards] for p in poses]
    if intrinsics is None:
        fitted = []
        for i in range(n_cam):
            views = [v for f in found if (v := f[i]) is not None]
            if len(views) < MIN_VIEWS:
                raise CalibrationError(f"camera {names[i]} saw the board in {len(views)} poses")
            fitted.append(calibrate_points([v[0] for v in views], [v[1] for v in views], size))
        intrinsics = fitted
    if len(intrinsics) != n_cam:
        raise CalibrationError(f"{len(intrinsics)} intrinsics for {n_cam} cameras")

    # 2. Poses of cameras 2..n relative to camera 1 (x_ci = R_i x_c1 + T_i).
    rel_r, rel_t, rms = [np.eye(3)], [np.zeros(3)], [0.0]
    for i in range(1, n_cam):
        pairs = [common_points(f[0], f[i]) for f in found]
        shared = [p for p in pairs if p is not None]
        if len(shared) < MIN_VIEWS:
            raise CalibrationError(
                f"cameras {names[0]} and {names[i]} saw the board together in {len(shared)} "
                f"poses; need {MIN_VIEWS}"
            )
        a, b = intrinsics[0], intrinsics[i]
        err, *_, r, t, _, _ = cv2.stereoCalibrate(
            [p[0] for p in shared],
            [p[1] for p in shared],
            [p[2] for p in shared],
            a.camera_matrix,
            a.dist_coeffs,
            b.camera_matrix,
            b.dist_coeffs,
            size,
            flags=cv2.CALIB_FIX_INTRINSIC,
        )
        rel_r.append(np.asarray(r, np.float64))
        rel_t.append(np.asarray(t, np.float64).ravel())
        rms.append(float(err))

    # 3. Spots in camera 1's frame, on each pose's board plane.
    spots, planes = [], []
    for k, (pose, f) in enumerate(zip(poses, found, strict=True)):
        if f[0] is None:
            continue
        ok, rvec, tvec = cv2.solvePnP(
            f[0][0], f[0][1], intrinsics[0].camera_matrix, intrinsics[0].dist_coeffs
        )
        if not ok:
            continue
        rb = cv2.Rodrigues(rvec)[0]
        normal = np.asarray(rb[:, 2], np.float64)
        offset = float(normal @ tvec.ravel())
        hits = []
        for i in range(n_cam):
            try:
                spot = detector.find(pose.spots[i])
            except SpotError as exc:
                raise CalibrationError(f"pose {k}, camera {names[i]}: {exc}") from exc
            centre, ray = pixel_ray(
                intrinsics[i].camera_matrix,
                intrinsics[i].dist_coeffs,
                rel_r[i],
                rel_t[i],
                (spot.x, spot.y),
            )
            hits.append((centre, ray))
        spots.append(np.mean([_ray_plane(c, d, normal, offset) for c, d in hits], axis=0))
        planes.append((normal, offset, hits))
    if len(spots) < 2:
        raise CalibrationError(f"only {len(spots)} poses gave a board pose and spots; need 2")
    centre, beam, residual = _fit_line(np.asarray(spots))

    # 4. The rig frame.
    cam_centres = np.asarray([-r.T @ t for r, t in zip(rel_r, rel_t, strict=True)])
    if beam @ (centre - cam_centres.mean(axis=0)) < 0:
        beam = -beam  # the beam points away from the cameras
    mid = cam_centres.mean(axis=0)
    origin = centre + ((mid - centre) @ beam) * beam
    toward = cam_centres[0] - origin
    y_axis = toward - (toward @ beam) * beam
    if np.linalg.norm(y_axis) < 1e-6:
        raise CalibrationError("camera 1 sits on the beam: the rig frame is undefined")
    y_axis /= np.linalg.norm(y_axis)
    axes = np.stack([np.cross(y_axis, beam), y_axis, beam])  # rows: rig x, y, z in c1 frame
    cameras = []
    for i in range(n_cam):
        r_rig = rel_r[i] @ axes.T
        t_rig = rel_r[i] @ origin + rel_t[i]
        cal = intrinsics[i]
        cameras.append(
            {
                "name": names[i],
                "camera_matrix": cal.camera_matrix.tolist(),
                "dist_coeffs": cal.dist_coeffs.ravel().tolist(),
                "R": r_rig.tolist(),
                "t": t_rig.tolist(),
                "image_size": list(cal.image_size),
            }
        )

    # 5. Error model: per pose, the truth on the board plane and each camera's estimate.
    truths, estimates = [], []
    for normal, offset, hits in planes:
        hit = _ray_plane(origin, beam, normal, offset)
        truths.append(float((hit - origin) @ beam))
        estimates.append([closest_approach(c, d, beam, origin) for c, d in hits])
    order = np.argsort(truths)
    groups: list[list[int]] = []
    for idx in order:
        if groups and truths[idx] - truths[groups[-1][-1]] < DEPTH_GAP_MM:
            groups[-1].append(int(idx))
        else:
            groups.append([int(idx)])
    usable = [g for g in groups if len(g) >= 2]
    rig: dict[str, Any] = {
        "units": "mm",
        "laser": {"origin": [0.0, 0.0, 0.0], "direction": [0.0, 0.0, 1.0]},
        "cameras": cameras,
    }
    depths: tuple[float, ...] = ()
    if len(usable) >= 1:
        errors = [
            [[e - truths[j] for e in estimates[j]] for j in g[: min(len(u) for u in usable)]]
            for g in usable
        ]
        depths = tuple(float(np.mean([truths[j] for j in g])) for g in usable)
        model = ErrorModel.fit(depths, np.asarray(errors) + np.asarray(depths)[:, None, None])
        rig["error_model"] = model.to_json()
    return RigCalibration(
        rig_json=rig,
        stereo_rms_px=tuple(rms),
        beam_residual_mm=residual,
        poses_used=len(spots),
        depths_mm=depths,
    )
