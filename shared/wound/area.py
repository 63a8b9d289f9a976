"""True skin area of a wound from the rig's calibrated views.

1. **Depth around the wound** by matching along epipolar lines: on a grid of points of the
   reference camera's view around the wound, each point's patch (normalised
   cross-correlation) is searched in the other cameras along the ray's projection over a depth
   range about the laser distance; the best depths, refined to sub-step by a parabola, give
   3-D points (rig frame). Poorly textured or ambiguous points are dropped.
2. **A fitted surface**: a cubic height field over the points' best-fit plane (enough for
   the curvature of an arm, leg or abdomen over a wound's extent; lower orders when there are
   few points), fitted robustly (Huber IRLS). Measured on the simulated limb: quadratic
   -1.5..+0.7 %, cubic -0.4..+1.0 %, quartic -1.6..+3.2 % area error (it overfits).
3. **Area**: every wound pixel's ray meets the surface; the area is the sum over pixels of the
   parallelogram spanned by the 3-D steps to the neighbouring pixels (the surface Jacobian),
   so a slanted or curved patch counts its true extent. Length and width are the extents
   along the principal axes on the surface, perimeter the 3-D length of the outline.

The naive alternative, ``projected_area_mm2`` (pixel count x (distance / f)^2), is what a
single camera and the laser give; the benchmark reports both.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError
from shared.vision.calibration import pixel_rays
from shared.vision.rig import Rig, RigCamera

F64 = NDArray[np.float64]
PATCH = 15
MIN_POINTS = 12


class AreaError(InputError):
    """The views or the mask cannot give an area (the message says why)."""


@dataclass(frozen=True)
class WoundGeometry:
    """The wound measured on the skin surface (mm, mm^2), and how it was obtained."""

    area_mm2: float
    projected_area_mm2: float
    length_mm: float
    width_mm: float
    perimeter_mm: float
    surface_points: int
    surface_rms_mm: float


def _camera_centre(cam: RigCamera) -> F64:
    return np.asarray(-cam.rotation.T @ cam.translation, np.float64)


def _rays(cam: RigCamera, pixels: F64) -> F64:
    """Unit rig-frame directions through (N, 2) pixels of ``cam``."""
    return pixel_rays(cam.camera_matrix, cam.dist_coeffs, cam.rotation, pixels)


def _project(cam: RigCamera, points: F64) -> F64:
    rvec = cv2.Rodrigues(cam.rotation)[0]
    px = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, cam.translation, cam.camera_matrix,
                           cam.dist_coeffs)[0]  # fmt: skip
    return np.asarray(px.reshape(-1, 2), np.float64)


def _patches(gray: NDArray[np.float32], pixels: F64, patch: int = PATCH) -> NDArray[np.float32]:
    """(N, patch*patch) bilinear patches around (N, 2) pixels, each zero-mean unit-norm."""
    r = patch // 2
    offs = np.arange(-r, r + 1, dtype=np.float32)
    ox, oy = np.meshgrid(offs, offs)
    mx = (pixels[:, 0, None] + ox.ravel()[None]).astype(np.float32)
    my = (pixels[:, 1, None] + oy.ravel()[None]).astype(np.float32)
    vals = cv2.remap(
        gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan
    )
    with np.errstate(invalid="ignore"):
        inside = ~np.isnan(vals).any(axis=1, keepdims=True)  # patches off the image: NaN
        vals = np.where(inside, vals, 0.0)
    vals = vals - vals.mean(axis=1, keepdims=True)
    norm = np.sqrt(np.sum(vals * vals, axis=1, keepdims=True))
    vals = np.where(inside, vals, np.nan)
    return np.asarray(vals / np.maximum(norm, 1e-6), np.float32)


def surface_points(
    rig: Rig,
    grays: Sequence[NDArray[np.uint8] | NDArray[np.float32]],
    seeds_px: F64,
    depth_mm: float | F64,
    span_mm: float = 60.0,
    step_mm: float = 0.25,
    reference: int = 0,
    min_ncc: float = 0.7,
    keep_all: bool = False,
    patch: int = PATCH,
) -> F64:
    """3-D points (M, 3), rig frame, of the skin seen at ``seeds_px`` in the reference view.

    Depths along each seed's ray from ``depth_mm - span/2`` to ``depth_mm + span/2`` (mm from
    the reference camera's centre; one depth for all seeds or one per seed) are scored by the
    mean NCC of the patch in every other view; a point is kept when its best score exceeds
    ``min_ncc`` and is a clear peak.
    With ``keep_all`` the result has one row per seed, NaN where none was kept; ``patch`` is
    the NCC window's side, pixels.
    """
    ref = rig.cameras[reference]
    imgs = [np.asarray(g, np.float32) for g in grays]
    centre = _camera_centre(ref)
    dirs = _rays(ref, seeds_px)
    ref_patch = _patches(imgs[reference], seeds_px, patch)
    offsets = np.arange(-span_mm / 2, span_mm / 2, step_mm)
    base = np.broadcast_to(np.asarray(depth_mm, np.float64), (len(seeds_px),))
    score = np.zeros((len(offsets), len(seeds_px)), np.float32)
    others = [i for i in range(len(rig.cameras)) if i != reference]
    for k, off in enumerate(offsets):
        pts = centre + (base + off)[:, None] * dirs
        total = np.zeros(len(seeds_px), np.float32)
        for i in others:
            other = _patches(imgs[i], _project(rig.cameras[i], pts), patch)
            total += np.nan_to_num(np.sum(other * ref_patch, axis=1), nan=-1.0)
        score[k] = total / len(others)
    best = np.argmax(score, axis=0)
    cols = np.arange(len(seeds_px))
    peak = score[best, cols]
    ok = (peak > min_ncc) & (best > 0) & (best < len(offsets) - 1)
    # Sub-step refinement: the parabola through the peak and its neighbours.
    b = np.clip(best, 1, len(offsets) - 2)
    s0, s1, s2 = score[b - 1, cols], score[b, cols], score[b + 1, cols]
    denom = s0 - 2 * s1 + s2
    shift = np.where(np.abs(denom) > 1e-9, 0.5 * (s0 - s2) / np.where(denom == 0, 1, denom), 0.0)
    d_best = base + offsets[b] + np.clip(shift, -1, 1) * step_mm
    pts = centre + d_best[:, None] * dirs
    if keep_all:
        return np.asarray(np.where(ok[:, None], pts, np.nan), np.float64)
    return np.asarray(pts[ok], np.float64)


@dataclass(frozen=True)
class HeightField:
    """z' = poly(x', y') in a local frame (origin, axes rows = x', y', z')."""

    origin: F64
    axes: F64
    coeffs: F64
    rms_mm: float

    def intersect(self, centre: F64, dirs: F64) -> F64:
        """Points (N, 3) where rays ``centre + s dirs`` meet the surface (Newton on s)."""
        o = self.axes @ (centre - self.origin)
        d = dirs @ self.axes.T
        s = -o[2] / d[:, 2]  # start on the local plane
        for _ in range(20):
            p = o + s[:, None] * d
            f = p[:, 2] - _poly(self.coeffs, p[:, 0], p[:, 1])
            gx, gy = _poly_grad(self.coeffs, p[:, 0], p[:, 1])
            df = d[:, 2] - gx * d[:, 0] - gy * d[:, 1]
            s = s - f / np.where(np.abs(df) < 1e-9, 1e-9, df)
        local = o + s[:, None] * d
        return np.asarray(self.origin + local @ self.axes, np.float64)


def _terms(x: F64, y: F64, order: int) -> F64:
    cols = [np.ones_like(x), x, y]
    if order >= 2:
        cols += [x * x, x * y, y * y]
    if order >= 3:
        cols += [x**3, x * x * y, x * y * y, y**3]
    if order >= 4:
        cols += [x**4, x**3 * y, x * x * y * y, x * y**3, y**4]
    return np.stack(cols, axis=1)


def _poly(c: F64, x: F64, y: F64) -> F64:
    order = {3: 1, 6: 2, 10: 3, 15: 4}[len(c)]
    return np.asarray(_terms(x, y, order) @ c, np.float64)


def _poly_grad(c: F64, x: F64, y: F64, h: float = 1e-3) -> tuple[F64, F64]:
    return (_poly(c, x + h, y) - _poly(c, x - h, y)) / (2 * h), (
        _poly(c, x, y + h) - _poly(c, x, y - h)
    ) / (2 * h)


def fit_surface(points: F64, order: int = 3) -> HeightField:
    """Robust polynomial height field through (N, 3) points (order lowered when few)."""
    if len(points) < MIN_POINTS:
        raise AreaError(
            f"only {len(points)} skin points matched around the wound; need {MIN_POINTS}"
        )
    origin = points.mean(axis=0)
    _, _, vt = np.linalg.svd(points - origin)
    axes = vt if np.linalg.det(vt) > 0 else vt * np.array([[1], [1], [-1]])
    local = (points - origin) @ axes.T
    while order > 1 and len(points) < 4 * {1: 3, 2: 6, 3: 10, 4: 15}[order]:
        order -= 1
    a = _terms(local[:, 0], local[:, 1], order)
    w = np.ones(len(points))
    for _ in range(10):  # Huber IRLS
        coeffs, *_ = np.linalg.lstsq(a * w[:, None], local[:, 2] * w, rcond=None)
        r = local[:, 2] - a @ coeffs
        scale = 1.4826 * np.median(np.abs(r)) + 1e-6
        w = np.sqrt(np.minimum(1.0, 1.5 * scale / np.maximum(np.abs(r), 1e-12)))
    rms = float(np.sqrt(np.mean((local[:, 2] - a @ coeffs) ** 2)))
    return HeightField(origin, axes, np.asarray(coeffs, np.float64), rms)


def measure_wound(
    rig: Rig,
    images: Sequence[NDArray[np.uint8]],
    mask: NDArray[np.bool_],
    distance_mm: float,
    reference: int = 0,
    grid_px: int = 6,
    margin_px: int = 40,
) -> WoundGeometry:
    """Area, length, width and perimeter of the wound ``mask`` (reference view) on the skin.

    ``distance_mm`` is the laser distance (the depth search is centred on it).
    """
    if len(images) != len(rig.cameras):
        raise AreaError(f"the rig has {len(rig.cameras)} cameras, got {len(images)} images")
    if mask.dtype != np.bool_ or mask.shape != images[reference].shape[:2] or not mask.any():
        raise AreaError(
            "the wound mask must be a non-empty bool array of the reference view's size"
        )
    grays = [
        np.asarray(g if g.ndim == 2 else cv2.cvtColor(g, cv2.COLOR_BGR2GRAY), np.uint8)
        for g in images
    ]
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    x0, x1 = max(xs.min() - margin_px, PATCH), min(xs.max() + margin_px, w - PATCH)
    y0, y1 = max(ys.min() - margin_px, PATCH), min(ys.max() + margin_px, h - PATCH)
    gx, gy = np.meshgrid(np.arange(x0, x1, grid_px), np.arange(y0, y1, grid_px))
    seeds = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float64)
    ref = rig.cameras[reference]
    centre = _camera_centre(ref)
    laser_point = rig.laser_origin + distance_mm * rig.laser_direction
    depth = float(np.linalg.norm(laser_point - centre))
    points = surface_points(rig, grays, seeds, depth, reference=reference)
    surface = fit_surface(points)
    # Pixel corners of every wound pixel: the Jacobian area of each pixel.
    gy2, gx2 = np.mgrid[y0 - 1 : y1 + 2, x0 - 1 : x1 + 2]
    grid = np.stack([gx2.ravel(), gy2.ravel()], axis=1).astype(np.float64)
    world = surface.intersect(centre, _rays(ref, grid)).reshape(gy2.shape + (3,))
    du = world[1:-1, 2:] - world[1:-1, :-2]
    dv = world[2:, 1:-1] - world[:-2, 1:-1]
    cell = 0.25 * np.linalg.norm(np.cross(du, dv), axis=-1)  # central differences span 2 px
    sub = mask[y0 : y1 + 1, x0 : x1 + 1]
    area = float(cell[: sub.shape[0], : sub.shape[1]][sub].sum())
    inner = world[1:-1, 1:-1][: sub.shape[0], : sub.shape[1]]
    pts3 = inner[sub]
    centred = pts3 - pts3.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    proj = centred @ vt[:2].T
    length, width = float(np.ptp(proj[:, 0])), float(np.ptp(proj[:, 1]))
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    outline = max(contours, key=len).reshape(-1, 2).astype(np.float64)
    ring = surface.intersect(centre, _rays(ref, outline))
    perimeter = float(np.linalg.norm(np.diff(np.vstack([ring, ring[:1]]), axis=0), axis=1).sum())
    f = float(np.sqrt(ref.camera_matrix[0, 0] * ref.camera_matrix[1, 1]))
    projected = float(mask.sum()) * (depth / f) ** 2
    return WoundGeometry(area, projected, length, width, perimeter, len(points), surface.rms_mm)
