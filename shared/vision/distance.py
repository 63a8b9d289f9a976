"""Distance from the laser to the target, from the four cameras' rays (seed section 3.3).

Frame: the rig frame, millimetres, the laser source ``C0`` at the origin unless given. Each
camera ``i`` has a centre ``C_i`` and measures a unit direction ``u_i`` towards the laser spot
``T`` (a pan/tilt camera from its angles, eq. 8; a fixed camera from the spot's sub-pixel
position and its calibration). The laser beam leaves ``C0`` along ``u_0``; ``h = |C0 T|``.

Three estimators of ``h`` per camera or jointly:

- :func:`seed_h_y_axis`: eqs. (16)/(17) as written, for cameras on the Y axis of the seed's
  cross; (18)/(19) for the X-axis cameras are inconsistent (SEED-NOTES) and not offered.
- :func:`law_of_sines`: the general form from the triangle ``C0 C_i T``, any geometry:
  ``h = |b| sin(A_i) / sin(A_0 + A_i)`` with ``b = C_i - C0``, ``A_0`` the angle between
  ``u_0`` and ``b``, ``A_i`` the angle between ``u_i`` and ``-b``. It equals (16)/(17) in the
  seed's geometry (see the tests).
- :func:`closest_approach`: the point of the beam nearest to camera ``i``'s ray (exact when
  they meet, well defined when noise makes them skew); :func:`least_squares_point` intersects
  all rays at once, as a cross-check.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.errors import InputError

Vector = NDArray[np.float64]


class GeometryError(InputError):
    """The rays cannot give a distance (parallel, degenerate or pointing away)."""


def _unit(v: ArrayLike, name: str) -> Vector:
    a = np.asarray(v, dtype=np.float64).reshape(3)
    n = float(np.linalg.norm(a))
    if not np.isfinite(n) or n == 0.0:
        raise GeometryError(f"{name} must be a non-zero finite 3-vector")
    return a / n


def _angle(a: Vector, b: Vector) -> float:
    """Angle between unit vectors, radians (stable near 0 and pi)."""
    return float(np.arctan2(np.linalg.norm(np.cross(a, b)), np.dot(a, b)))


def direction_from_angles(theta: float, phi: float) -> Vector:
    """Unit vector of spherical angles (seed eq. 8): ``theta`` from the x axis in the xy plane,
    ``phi`` up from the xy plane, radians. Returns (3,) float64."""
    return np.array(
        [np.cos(theta) * np.cos(phi), np.sin(theta) * np.cos(phi), np.sin(phi)], dtype=np.float64
    )


def seed_h_y_axis(baseline_mm: float, alpha_i: float, alpha_0: float, side: int) -> float:
    """Seed eqs. (16) (camera at ``+Y``, ``side=+1``) and (17) (at ``-Y``, ``side=-1``).

    ``alpha_i``, ``alpha_0``: angles (radians) of the camera's and the laser's directions to the
    target with the +Y axis (eq. 11). Returns ``h`` in the units of ``baseline_mm``.
    """
    if side == 1:
        denom = np.sin(alpha_i - alpha_0)
    elif side == -1:
        denom = np.sin(alpha_0 - alpha_i)
    else:
        raise GeometryError("side must be +1 (eq. 16) or -1 (eq. 17)")
    if abs(denom) < 1e-12:
        raise GeometryError("the camera ray is parallel to the laser beam")
    return float(baseline_mm * np.sin(alpha_i) / denom)


def law_of_sines(
    camera_centre: ArrayLike,
    camera_dir: ArrayLike,
    laser_dir: ArrayLike,
    laser_origin: ArrayLike = (0.0, 0.0, 0.0),
) -> float:
    """``h`` from the triangle laser source - camera - spot (general vector form).

    Parameters
    ----------
    camera_centre : (3,) array_like
        ``C_i``, mm.
    camera_dir, laser_dir : (3,) array_like
        Directions from ``C_i`` and from ``C0`` towards the spot (need not be unit).
    laser_origin : (3,) array_like
        ``C0``, mm.
    """
    c0 = np.asarray(laser_origin, dtype=np.float64).reshape(3)
    b = np.asarray(camera_centre, dtype=np.float64).reshape(3) - c0
    length = float(np.linalg.norm(b))
    if length == 0.0:
        raise GeometryError("the camera sits at the laser source: no baseline")
    b_unit = b / length
    a0 = _angle(_unit(laser_dir, "laser direction"), b_unit)
    ai = _angle(_unit(camera_dir, "camera direction"), -b_unit)
    denom = np.sin(a0 + ai)
    if a0 + ai >= np.pi or abs(denom) < 1e-12:
        raise GeometryError("the camera ray and the laser beam do not meet in front of the rig")
    return float(length * np.sin(ai) / denom)


def closest_approach(
    camera_centre: ArrayLike,
    camera_dir: ArrayLike,
    laser_dir: ArrayLike,
    laser_origin: ArrayLike = (0.0, 0.0, 0.0),
) -> float:
    """Distance along the beam to its point nearest the camera's ray, mm."""
    c0 = np.asarray(laser_origin, dtype=np.float64).reshape(3)
    ci = np.asarray(camera_centre, dtype=np.float64).reshape(3)
    u0 = _unit(laser_dir, "laser direction")
    ui = _unit(camera_dir, "camera direction")
    w = c0 - ci
    b = float(np.dot(u0, ui))
    denom = 1.0 - b * b
    if denom < 1e-12:
        raise GeometryError("the camera ray is parallel to the laser beam")
    d, e = float(np.dot(u0, w)), float(np.dot(ui, w))
    s = (b * e - d) / denom  # along the beam
    t = (e - b * d) / denom  # along the camera ray
    if s <= 0.0 or t <= 0.0:
        raise GeometryError("the rays meet behind the laser source or behind the camera")
    return float(s)


def least_squares_point(origins: ArrayLike, directions: ArrayLike) -> Vector:
    """The point nearest (least squares) to all rays.

    Parameters
    ----------
    origins, directions : (N, 3) array_like
        One ray per row (N >= 2, not all parallel), mm.

    Returns
    -------
    (3,) ndarray of float64
        The point minimising the sum of squared distances to the rays' lines.
    """
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    if o.shape != d.shape or o.shape[0] < 2:
        raise GeometryError("need at least two rays, each with an origin and a direction")
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    eye = np.eye(3)
    a = np.zeros((3, 3))
    rhs = np.zeros(3)
    for oi, di in zip(o, d, strict=True):
        p = eye - np.outer(di, di)  # projector onto the plane normal to the ray
        a += p
        rhs += p @ oi
    if np.linalg.cond(a) > 1e12:
        raise GeometryError("the rays are (nearly) parallel: no intersection point")
    return np.asarray(np.linalg.solve(a, rhs), dtype=np.float64)
