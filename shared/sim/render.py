"""Ray-cast rendering of textured surfaces through calibrated pinhole cameras with distortion.

Every pixel (sampled ``supersample`` x ``supersample`` times inside its footprint) is
undistorted into a ray, the ray is intersected with the surface, and the surface texture is
read at the hit point's *surface coordinates* (u, v) in millimetres. Surface coordinates are
isometric (arc length on a cylinder), so an area in (u, v) is the true skin area.

Conventions are the calibration module's: x_cam = R x_world + t, mm; pixel centres at
integer coordinates.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.vision.calibration import pixel_rays

Texture = Callable[[NDArray[np.float64], NDArray[np.float64]], NDArray[np.float64]]
F64 = NDArray[np.float64]


@dataclass(frozen=True)
class Camera:
    """One pinhole camera.

    Attributes
    ----------
    camera_matrix : (3, 3) ndarray
        K, pixels.
    dist_coeffs : (5,) ndarray
        k1, k2, p1, p2, k3.
    rotation : (3, 3) ndarray
        World to camera rotation R.
    translation : (3,) ndarray
        t, mm.
    size : (int, int)
        (width, height), pixels.
    """

    camera_matrix: F64
    dist_coeffs: F64
    rotation: F64
    translation: F64
    size: tuple[int, int]

    @property
    def centre(self) -> F64:
        """The optical centre in world coordinates, mm."""
        return np.asarray(-self.rotation.T @ self.translation, np.float64)

    def project(self, points: F64) -> F64:
        """(N, 2) pixels of (N, 3) world points."""
        rvec = cv2.Rodrigues(self.rotation)[0]
        pts = np.asarray(points, np.float64).reshape(-1, 1, 3)
        px = cv2.projectPoints(pts, rvec, self.translation, self.camera_matrix, self.dist_coeffs)
        return np.asarray(px[0].reshape(-1, 2), np.float64)

    def rays(self, pixels: F64) -> F64:
        """Unit world directions (N, 3) of the rays through (N, 2) pixels."""
        return self.to_world(_camera_rays(self.camera_matrix, self.dist_coeffs, pixels))

    def to_world(self, cam_dirs: F64) -> F64:
        """Camera-frame directions (N, 3) turned into the world frame."""
        return np.asarray(cam_dirs @ self.rotation, np.float64)  # R^T applied to each row

    def pixel_grid_rays(self, supersample: int) -> F64:
        """Camera-frame unit rays of every sample, (supersample^2, H*W, 3); cached per
        intrinsics, so many poses of one camera undistort once."""
        key = (
            tuple(self.camera_matrix.ravel().tolist()),
            tuple(np.ravel(self.dist_coeffs).tolist()),
            self.size,
            supersample,
        )
        return _grid_rays(key)


def _camera_rays(k: F64, dist: F64, pixels: F64) -> F64:
    """Camera-frame unit directions (N, 3) through (N, 2) distorted pixels."""
    return pixel_rays(k, dist, np.eye(3), pixels)


@functools.lru_cache(maxsize=4)
def _grid_rays(key: tuple[tuple[float, ...], tuple[float, ...], tuple[int, int], int]) -> F64:
    k_flat, dist, (w, h), n = key
    k = np.asarray(k_flat, np.float64).reshape(3, 3)
    offsets = (np.arange(n) + 0.5) / n - 0.5 if n > 1 else np.zeros(1)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    out = np.empty((n * n, h * w, 3))
    for i, (oy, ox) in enumerate((oy, ox) for oy in offsets for ox in offsets):
        px = np.stack([xs.ravel() + ox, ys.ravel() + oy], axis=1)
        out[i] = _camera_rays(k, np.asarray(dist), px)
    out.setflags(write=False)
    return out


class Surface:
    """A surface the rays hit: ``intersect`` gives ray lengths and (u, v) surface mm."""

    def intersect(self, origin: F64, dirs: F64) -> tuple[F64, F64, F64]:
        """(s, u, v) for rays ``origin + s * dirs``; s is NaN where the ray misses."""
        raise NotImplementedError

    def point(self, u: F64, v: F64) -> F64:
        """World points (N, 3) of surface coordinates."""
        raise NotImplementedError


@dataclass(frozen=True)
class Plane(Surface):
    """The plane through ``origin`` spanned by unit ``u_axis`` and ``v_axis`` (orthogonal)."""

    origin: F64
    u_axis: F64
    v_axis: F64

    @property
    def normal(self) -> F64:
        return np.asarray(np.cross(self.u_axis, self.v_axis), np.float64)

    def intersect(self, origin: F64, dirs: F64) -> tuple[F64, F64, F64]:
        n = self.normal
        denom = dirs @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            s = ((self.origin - origin) @ n) / denom
        s = np.where(s > 0, s, np.nan)
        rel = origin + s[:, None] * dirs - self.origin
        return s, rel @ self.u_axis, rel @ self.v_axis

    def point(self, u: F64, v: F64) -> F64:
        u, v = np.atleast_1d(u), np.atleast_1d(v)
        return np.asarray(self.origin + u[:, None] * self.u_axis + v[:, None] * self.v_axis)

    def locate(self, points: F64) -> tuple[F64, F64, F64]:
        """(u, v, height) of (N, 3) points: the foot on the plane and the signed distance
        towards the viewer's side (the side the rig's origin is on)."""
        rel = points - self.origin
        n = self.normal
        side = 1.0 if (-self.origin) @ n > 0 else -1.0
        return rel @ self.u_axis, rel @ self.v_axis, side * (rel @ n)


@dataclass(frozen=True)
class Cylinder(Surface):
    """A limb: a cylinder of ``radius_mm`` about the line through ``centre`` along unit
    ``axis``; (u, v) = (arc length from the meridian facing ``-facing``, distance along the
    axis). ``facing`` is the unit direction from the axis towards the viewer's side is
    ``-facing`` (the camera looks along ``facing``)."""

    centre: F64
    axis: F64
    facing: F64
    radius_mm: float

    def _frame(self) -> tuple[F64, F64]:
        toward = -(self.facing - (self.facing @ self.axis) * self.axis)
        toward = toward / np.linalg.norm(toward)
        side = np.cross(self.axis, toward)
        return np.asarray(toward), np.asarray(side)

    def intersect(self, origin: F64, dirs: F64) -> tuple[F64, F64, F64]:
        a = self.axis
        oc = origin - self.centre
        d_perp = dirs - (dirs @ a)[:, None] * a
        o_perp = oc - (oc @ a) * a
        qa = np.sum(d_perp * d_perp, axis=1)
        qb = 2 * d_perp @ o_perp
        qc = o_perp @ o_perp - self.radius_mm**2
        disc = qb * qb - 4 * qa * qc
        with np.errstate(invalid="ignore", divide="ignore"):
            s = (-qb - np.sqrt(disc)) / (2 * qa)  # the near side
        s = np.where((disc >= 0) & (s > 0), s, np.nan)
        rel = oc + s[:, None] * dirs
        toward, side = self._frame()
        angle = np.arctan2(rel @ side, rel @ toward)
        return s, self.radius_mm * angle, rel @ a

    def point(self, u: F64, v: F64) -> F64:
        u, v = np.atleast_1d(u), np.atleast_1d(v)
        toward, side = self._frame()
        angle = u / self.radius_mm
        radial = np.cos(angle)[:, None] * toward + np.sin(angle)[:, None] * side
        return np.asarray(self.centre + self.radius_mm * radial + v[:, None] * self.axis)

    def locate(self, points: F64) -> tuple[F64, F64, F64]:
        """(u, v, height) of (N, 3) points: the foot on the cylinder and the radial height
        above it (outwards positive)."""
        rel = points - self.centre
        v = rel @ self.axis
        perp = rel - v[:, None] * self.axis
        toward, side = self._frame()
        angle = np.arctan2(perp @ side, perp @ toward)
        return self.radius_mm * angle, v, np.linalg.norm(perp, axis=1) - self.radius_mm


@dataclass(frozen=True)
class Displaced(Surface):
    """A :class:`Plane` or :class:`Cylinder` displaced along its normal (towards the viewer)
    by ``height(u, v)`` mm, zero outside ``(u - cu)^2 + (v - cv)^2 <= reach^2`` of each
    ``(cu, cv, reach)`` in ``supports``; (u, v) of a hit are its foot on the base, so a
    texture painted in base coordinates sits on the bump."""

    base: Plane | Cylinder
    height: Texture
    supports: tuple[tuple[float, float, float], ...]

    def intersect(self, origin: F64, dirs: F64) -> tuple[F64, F64, F64]:
        s, u, v = self.base.intersect(origin, dirs)
        near = np.zeros(len(s), bool)
        for cu, cv, reach in self.supports:  # the bump's slope shifts hits by ~h tan(view)
            with np.errstate(invalid="ignore"):
                near |= (u - cu) ** 2 + (v - cv) ** 2 <= (reach + 6.0) ** 2
        idx = np.nonzero(near)[0]
        if len(idx) == 0:
            return s, u, v
        d, t = dirs[idx], s[idx].copy()

        def gap(t: F64) -> tuple[F64, F64, F64]:
            fu, fv, h = self.base.locate(origin + t[:, None] * d)
            return h - self.height(fu, fv), fu, fv

        f, fu, fv = gap(t)
        step = np.full(len(t), 1e-3)
        t_prev, f_prev = t - step, gap(t - step)[0]
        for _ in range(40):  # secant on the ray length: height above the base = the bump's
            slope = (f - f_prev) / np.where(np.abs(t - t_prev) < 1e-12, 1e-12, t - t_prev)
            slope = np.where(np.abs(slope) < 1e-6, -1.0, slope)
            t_new = t - np.clip(f / slope, -4.0, 4.0)
            t_prev, f_prev, t = t, f, t_new
            f, fu, fv = gap(t)
            if np.all(np.abs(f) < 1e-7):
                break
        s, u, v = s.copy(), u.copy(), v.copy()
        s[idx], u[idx], v[idx] = t, fu, fv
        return s, u, v

    def point(self, u: F64, v: F64) -> F64:
        u, v = np.atleast_1d(u), np.atleast_1d(v)
        base = self.base.point(u, v)
        e = 1e-3
        du = self.base.point(u + e, v) - self.base.point(u - e, v)
        dv = self.base.point(u, v + e) - self.base.point(u, v - e)
        n = np.cross(du, dv)
        n = n / np.linalg.norm(n, axis=1, keepdims=True)
        n = np.where((np.sum(-base * n, axis=1) > 0)[:, None], n, -n)  # towards the origin
        return np.asarray(base + self.height(u, v)[:, None] * n, np.float64)


@dataclass
class Render:
    """What ``render`` returns: the image (float, 0..1, (H, W) or (H, W, C)) and, per pixel,
    the surface coordinates of the pixel centre (NaN where the ray misses)."""

    image: F64
    u: F64
    v: F64


def render(
    camera: Camera,
    surface: Surface,
    texture: Texture,
    supersample: int = 3,
    background: float = 0.0,
) -> Render:
    """Render ``texture`` on ``surface`` as ``camera`` sees it.

    Parameters
    ----------
    camera : Camera
    surface : Surface
    texture : callable
        ``texture(u, v)`` -> (N,) or (N, C) values in 0..1 for (N,) surface mm.
    supersample : int
        Samples per pixel along each axis (box filter over the pixel footprint).
    background : float
        Value where the ray misses the surface.
    """
    w, h = camera.size
    acc: F64 | None = None
    origin = camera.centre
    for cam_dirs in camera.pixel_grid_rays(supersample):
        s, u, v = surface.intersect(origin, camera.to_world(cam_dirs))
        hit = ~np.isnan(s)
        sample = texture(u[hit], v[hit])
        values = np.full((len(s), *sample.shape[1:]), background, np.float64)
        values[hit] = sample
        acc = values if acc is None else acc + values
    assert acc is not None
    image = acc / supersample**2
    _, u, v = surface.intersect(origin, camera.to_world(camera.pixel_grid_rays(1)[0]))
    shape = (h, w) if image.ndim == 1 else (h, w, image.shape[1])
    return Render(image.reshape(shape), u.reshape(h, w), v.reshape(h, w))


def chessboard_texture(square_mm: float, cols: int, rows: int, margin: int = 1) -> Texture:
    """A chessboard of ``cols`` x ``rows`` *inner corners* on a white sheet, the first inner
    corner at (u, v) = (0, 0), squares ``square_mm``, ``margin`` white squares around."""

    def texture(u: F64, v: F64) -> F64:
        i = np.floor(u / square_mm + 1)
        j = np.floor(v / square_mm + 1)
        inside = (i >= 0) & (i <= cols) & (j >= 0) & (j <= rows)
        paper = (i >= -margin) & (i <= cols + margin) & (j >= -margin) & (j <= rows + margin)
        black = inside & ((i + j) % 2 == 0)
        out = np.where(black, 0.08, np.where(paper, 0.92, 0.35))
        return np.asarray(out, np.float64)

    return texture


def to_uint8(
    image: F64, rng: np.random.Generator | None = None, noise: float = 0.0
) -> NDArray[np.uint8]:
    """Quantise 0..1 values to 8 bits, adding Gaussian sensor noise (std in levels) first."""
    levels = image * 255.0
    if rng is not None and noise > 0:
        levels = levels + rng.normal(0.0, noise, levels.shape)
    return np.asarray(np.clip(np.rint(levels), 0, 255), np.uint8)
