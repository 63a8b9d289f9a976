"""Infected regions in 3-D: each red region's area on the skin surface and its volume.

What is measured (CLARIFICATIONS: "from the 3-D surface, the elevation or depth of each region
relative to the surrounding skin fitted as a smooth surface, in mm^3, reported per region"):

1. **The regions** are those of :func:`shared.wound.colour.infected_region_masks` (periwound
   skin at least 3 a* redder than the far skin), each redrawn at its own *half maximum*: the
   pixels, connected to it, whose excess a* (smoothed over one pixel) reaches half the
   region's 90th-percentile excess. The half-maximum outline of a red patch lies on its true
   edge, where the colour rule's fixed threshold after 1 mm of smoothing draws it wider or
   narrower with the patch's redness.
2. **The surrounding skin**: the project has no dense four-view surface, so points are
   triangulated with the plane sweep of :func:`shared.wound.area.surface_points` (a 15x15
   NCC patch of the reference view searched along its ray in the other three views, the peak
   refined by a parabola) on a grid of the reference view: first on a ring of skin around the
   region (outside the region dilated by the patch's half width, not on the wound or another
   region), to which a height field is fitted robustly (Huber IRLS,
   :func:`shared.wound.area.fit_surface`): the skin as it would be without the region. Its
   order is chosen on the ring (:data:`SKIN_ORDER` ``"auto"``, :func:`_skin_order`): a
   quadratic where its curvature terms are significant (an F test, the points counted once
   per NCC patch), else a plane: on flat skin the quadratic's three extra terms, fitted on a
   ring and carried into the hole it surrounds, added ~0.05-0.1 mm of noise to the level under
   a large region (the error of the largest shallow regions).
3. **Elevation**: points on a 2-px grid over the region dilated by the patch's half width
   are swept in a narrow band about the fitted skin, then refined by surface-guided matching
   (:func:`_refine`: each patch laid on the current relief, its height offset scored by the NCC
   of *every pair* of views, not only of the reference against the others: the reference
   view's sensor noise, common to all three reference pairs, was most of the points' ~0.2 mm
   height noise); each point's height is its distance from the skin surface (towards the
   cameras positive), re-levelled on the ring of skin refined alike (a plane in the pixel
   coordinates, :data:`RELEVEL_ORDER`: the curvature is the skin fit's, from the denser swept
   ring points; a quadratic re-fit on the sparser refined ring put its own curvature noise
   under the region). **Volume** = the sum of
   height x the cell's area on the fitted skin over the grid cells inside the region's
   half-maximum outline (:data:`INTEGRATE_PX`; cells whose match failed take their
   neighbours' height): summing the rim band too would catch the relief that matching
   spreads past the rim, but for small regions that band is most of the cells and its noise
   outweighs it. Its magnitude is reported as ``volume_mm3``, its sign as ``kind`` (raised: a
   swelling; sunken: a crater; ``flat`` when the mean elevation is under :data:`FLAT_MM`).
   The parameters (all-pair scoring, :data:`REFINE_PASSES`, the centre-weighted NCC
   :data:`REFINE_SIGMA_PX`, :data:`INTEGRATE_PX`, the skin's order and the re-levelling's)
   were chosen on simulated scenes of other noise than the benchmark's (capture seeds 5000+,
   7000+ and 8000+; the benchmark's are 2026+): a Gaussian NCC window of 3 px with 5 passes
   (its updates are more local, so slower to converge) against a uniform one with 3, median
   11.4 / 9.8 -> 9.2 / 8.2 % (mean 19.0 / 17.0 -> 18.4 / 16.3 %) over the development
   scenes' 36 regions per surface, limb / plane. Tried there and not taken (no better or
   worse): more passes with the uniform window (5: 11.4 %), a wider first pass
   (:data:`REFINE_STEPS`), moving points whose best offset is at the sweep's end
   (:data:`REFINE_CLIP`), holding the grid outside the region at the skin's level
   (:data:`PIN_PX`), cubic and quartic re-levelling, and matching on all three channels (the
   region's rim, an edge in green and blue, then dominates its patches: median error 35-43 %
   against 11-14 %). Tried on the limb (seeds 7000+, 8000+; medians against 11.4 %, mean
   19.0 %) and not taken: every camera as the reference in turn, the four height maps
   averaged (:data:`REFERENCES_ALL`: 11.9 %; the errors are common to the four, the skin's
   texture not the sensor's noise: the limb's median is 6.1 % without sensor noise, its
   20 mm^2 regions still -95 to +3 %); a circular cylinder for the curved skin
   (:data:`SKIN_CYLINDER`, :func:`_cylinder_skin`: 13.9 %, with a 30 / 40 px ring 22.6 /
   33.7 %; the quadratic's two extra terms absorb the ring points' local errors that a
   cylinder carries into the hole); the NCC window 7 px (12.7 %); the matched image blurred
   1.2 / 1.6 px (13.6 / 14.3 %); the ring's skin points on 15 px patches
   (:data:`RING_PATCH`: 10.9 %, mean 19.6 %), the re-levelling on a 2 px ring grid
   (:data:`RELEVEL_STEP`: 11.3 %) or as an offset alone (:data:`RELEVEL_ORDER` 0: 10.9 %);
   the wound's and the other regions' pixels left out of the patches
   (:data:`MASK_EXCLUDED`: 10.9 %; with the chosen window and 5 passes 10.8 / 9.0 %).
4. **3-D area**: every region pixel's ray meets the fitted skin surface, and the area is the
   sum of the pixels' Jacobian parallelograms there (as the wound's, in
   :mod:`shared.wound.area`): the area on the skin around the region, not the image plane.

**Grade** (``grade_method="colour+volume"``, the default): the larger of the colour grade
(:data:`shared.wound.colour.GRADE_STEPS` on the region's mean excess a*) and a volume grade,
0 below 5 mm^3, 1 from 5, 2 from 25, 3 from 100 mm^3 (:data:`VOLUME_STEPS`). Source: the
IWGDF/IDSA classification of diabetic-foot infection (Lipsky et al., Clin Infect Dis 2012;
IWGDF guideline 2019/2023) counts local swelling or induration as a sign of infection on a par
with erythema, and the seed asks for "a degree of infection based on the volume of each one of
the infected areas"; the volume steps are ours (set so the simulator's range, 20-200 mm^2 at
0.5-3 mm, spans the grades), not a clinical validation. ``grade_method="colour"`` keeps the
colour-only grade. The whole: the regions' 3-D areas and volumes summed, its grade the worst
of the regions' and the periwound ring's colour grade (:func:`summary`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import stats
from scipy.interpolate import griddata

from shared.vision.rig import Rig
from shared.wound import colour
from shared.wound.area import (
    PATCH,
    AreaError,
    HeightField,
    _camera_centre,
    _poly,
    _project,
    _rays,
    _terms,
    fit_surface,
    surface_points,
)

F64 = NDArray[np.float64]
GradeMethod = Literal["colour+volume", "colour"]
#: Volume grade steps, mm^3 (grade 1, 2, 3 from each).
VOLUME_STEPS = (5.0, 25.0, 100.0)
#: A region whose mean elevation is under this (mm) is ``flat``.
FLAT_MM = 0.1
#: Sweep band about the fitted skin for the region's points, mm (+-).
BAND_MM = 5.0
#: The NCC window (pixels) and its score threshold over the region: smaller than the wound
#: area's (15 px), so the relief spreads less (measured on the simulated swellings: 15 px
#: lost ~45 % of a crater's volume, 11 px ~8 %).
CORE_PATCH = 9
CORE_NCC = 0.5
#: Gaussian blur (pixels) of the matched channel.
MATCH_BLUR_PX = 0.8
#: The BGR channels averaged into the matched image (:func:`match_image`).
MATCH_CHANNELS: tuple[int, ...] = (2,)
#: The NCC window (pixels) of the ring's points the skin is fitted to (None: CORE_PATCH).
RING_PATCH: int | None = None
#: The grid step (pixels) of the ring points the region's heights are re-levelled on.
RELEVEL_STEP = 4
#: The least width of the ring of skin fitted around a region, pixels.
RING_PX = 20
#: Regions larger than this (mm^2, in the photograph's plane) are diffuse erythema, not
#: measured in 3-D by the visit report.
MAX_AREA_MM2 = 400.0
#: Surface-guided matching passes over the region (:func:`_refine`; 3 against 2: median
#: 12.8 / 11.3 -> 11.4 / 9.9 % on the development scenes, limb / plane; 5 with the
#: centre-weighted NCC of :data:`REFINE_SIGMA_PX`, whose updates are more local and converge
#: more slowly).
REFINE_PASSES = 5
#: Each pass's (sweep span, step), mm, overriding :data:`REFINE_PASSES` passes of (1.2, 0.05)
#: when set.
REFINE_STEPS: tuple[tuple[float, float], ...] | None = None
#: Where a pass's best offset is at the end of its sweep: move the point by that end (True)
#: or leave it (False).
REFINE_CLIP = False
#: Grid points farther than this (pixels) outside the region's half-maximum outline are held
#: at the ring's level during the surface-guided passes (None: refined like the rest).
PIN_PX: float | None = None
#: The Gaussian window (pixels) of the NCC in :func:`_refine` (None: uniform over the patch;
#: 3 px with 5 passes against uniform with 3: median 11.4 / 9.8 -> 9.2 / 8.2 % on the
#: development scenes, limb / plane).
REFINE_SIGMA_PX: float | None = 3.0
#: The skin's order around a region: 2 (quadratic), or ``"auto"``: a plane where the
#: quadratic terms are not significant (:func:`_skin_order`).
SKIN_ORDER: int | str = "auto"
#: Where the skin is curved (order 2), fit a circular cylinder (a limb) instead of the
#: quadratic (:func:`_cylinder_skin`).
SKIN_CYLINDER = False
#: The F test's level in :func:`_skin_order`.
SKIN_F_P = 0.01
#: The highest order (1 to 4) of the re-levelling of the region's heights on the ring (at
#: most the skin's).
RELEVEL_ORDER = 1
#: The volume sums the grid cells at most this far (pixels) outside the region's half-maximum
#: outline (0: the region itself; the relief that matching spreads past the rim is lost, but
#: so is the noise of the rim band, which for small regions is most of the cells).
INTEGRATE_PX = 0.0
#: Score every pair of views in :func:`_refine`, not only the reference against the others
#: (the reference view's sensor noise is then not common to every term).
ALL_PAIRS = True
#: Leave the excluded pixels (the wound, the other regions) out of the NCC patches of
#: :func:`_refine`.
MASK_EXCLUDED = False
#: Refine the region's relief with every camera as the reference in turn (True), not only
#: the given one, and combine the height maps per grid point (:data:`REFERENCE_COMBINE`).
REFERENCES_ALL = False
#: How the height maps of :data:`REFERENCES_ALL` are combined: "mean" or "median".
REFERENCE_COMBINE = "mean"


@dataclass(frozen=True)
class RegionGeometry:
    """One infected region in 3-D (see the module docstring)."""

    colour: colour.InfectedRegion
    area_3d_mm2: float
    volume_mm3: float
    mean_elevation_mm: float
    peak_elevation_mm: float
    kind: str
    grade: int
    grade_colour: int
    grade_volume: int
    grade_method: str
    surface_points: int
    skin_rms_mm: float

    def to_json(self) -> dict[str, object]:
        out = self.colour.to_json()
        out.update(
            {
                "grade": self.grade,
                "grade_colour": self.grade_colour,
                "grade_volume": self.grade_volume,
                "grade_method": self.grade_method,
                "area_3d_mm2": round(self.area_3d_mm2, 2),
                "volume_mm3": round(self.volume_mm3, 2),
                "mean_elevation_mm": round(self.mean_elevation_mm, 3),
                "peak_elevation_mm": round(self.peak_elevation_mm, 3),
                "kind": self.kind,
                "surface_points": self.surface_points,
                "skin_rms_mm": round(self.skin_rms_mm, 3),
            }
        )
        return out


def volume_grade(volume_mm3: float) -> int:
    """0-3 by :data:`VOLUME_STEPS`."""
    return int(np.searchsorted(VOLUME_STEPS, abs(volume_mm3), side="right"))


def grade(colour_grade: int, volume_mm3: float, method: GradeMethod = "colour+volume") -> int:
    """A region's grade by ``method`` (see the module docstring)."""
    if method == "colour":
        return int(colour_grade)
    if method == "colour+volume":
        return max(int(colour_grade), volume_grade(volume_mm3))
    raise ValueError(f"unknown grade method {method!r}")


def half_max_masks(
    image: NDArray[np.uint8],
    wound_mask: NDArray[np.bool_],
    px_per_mm: float,
    seeds: Sequence[NDArray[np.bool_]],
) -> list[NDArray[np.bool_]]:
    """Each colour region redrawn at its half maximum (step 1 of the module docstring)."""
    dist_mm = cv2.distanceTransform((~wound_mask).astype(np.uint8), cv2.DIST_L2, 5) / px_per_mm
    far = (dist_mm > 12) & (dist_mm <= 24)
    a = colour.lab(image)[..., 1]
    skin = (~wound_mask).astype(np.float32)
    weight = cv2.GaussianBlur(skin, (0, 0), 1.0)
    smooth = cv2.GaussianBlur(a * skin, (0, 0), 1.0) / np.maximum(weight, 1e-6)
    excess = smooth - float(np.median(a[far]))
    grow = max(3, int(round(4 * px_per_mm)))
    out = []
    for seed in seeds:
        peak = float(np.percentile(excess[seed], 90))
        thr = max(colour.GRADE_STEPS[0], 0.5 * peak)
        near = cv2.dilate(seed.astype(np.uint8), np.ones((2 * grow + 1, 2 * grow + 1), np.uint8))
        cand = ((excess >= thr) & (near > 0) & (dist_mm > 0.5)).astype(np.uint8)
        n, labels = cv2.connectedComponents(cand, connectivity=8)
        keep = np.unique(labels[seed & (cand > 0)])
        region = np.isin(labels, keep[keep > 0])
        closed = cv2.morphologyEx(
            region.astype(np.uint8), cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8)
        )
        out.append(np.asarray((closed > 0) & ~wound_mask) if region.any() else seed)
    return out


def match_image(image: NDArray[np.uint8]) -> NDArray[np.float32]:
    """The (H, W) float32 image the views are matched on: the mean of the
    :data:`MATCH_CHANNELS` of a BGR ``image`` ((H, W, 3) uint8; a gray (H, W) one as it is),
    blurred by :data:`MATCH_BLUR_PX`."""
    if image.ndim == 2:
        chan = image.astype(np.float32)
    else:
        chan = image[..., list(MATCH_CHANNELS)].astype(np.float32).mean(axis=2)
    return np.asarray(cv2.GaussianBlur(chan, (0, 0), MATCH_BLUR_PX), np.float32)


def _disc(radius: int) -> NDArray[np.uint8]:
    return np.asarray(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1,) * 2))


def _grid(mask: NDArray[np.bool_], step: int) -> F64:
    ys, xs = np.nonzero(mask)
    sel = (xs % step == 0) & (ys % step == 0)
    return np.stack([xs[sel], ys[sel]], axis=1).astype(np.float64)


def _height(surface: HeightField, points: F64, viewer: F64) -> F64:
    """Signed height of ``points`` above ``surface`` (towards ``viewer`` positive)."""
    local = (points - surface.origin) @ surface.axes.T
    h = local[:, 2] - _poly(surface.coeffs, local[:, 0], local[:, 1])
    side = 1.0 if surface.axes[2] @ (viewer - surface.origin) > 0 else -1.0
    return np.asarray(side * h, np.float64)


def _pixel_areas(surface: HeightField, centre: F64, cam: Any, pixels: F64, half: float) -> F64:
    """Area on ``surface`` of the 2 half x 2 half pixel cell about each pixel."""

    def at(dx: float, dy: float) -> F64:
        return surface.intersect(centre, _rays(cam, pixels + np.array([dx, dy])))

    du = at(half, 0) - at(-half, 0)
    dv = at(0, half) - at(0, -half)
    return np.asarray(np.linalg.norm(np.cross(du, dv), axis=1), np.float64)


def _refine(
    rig: Rig,
    grays: Sequence[NDArray[np.uint8] | NDArray[np.float32]],
    reference: int,
    skin: HeightField,
    grid_px: F64,
    heights: F64,
    span_mm: float = 1.2,
    step_mm: float = 0.05,
    excluded: NDArray[np.bool_] | None = None,
) -> F64:
    """One pass of surface-guided matching: each grid point's patch is laid on the current
    relief (``heights`` on ``grid_px``, interpolated to every patch pixel, zero outside),
    and the patch's height offset that maximises the mean NCC in the other views is added to
    the point's height (parabola-refined; kept only where the peak is inside the sweep).
    ``excluded`` ((H, W) bool of the reference view): pixels left out of every patch."""
    cam = rig.cameras[reference]
    centre = _camera_centre(cam)
    r = CORE_PATCH // 2
    ox, oy = np.meshgrid(np.arange(-r, r + 1.0), np.arange(-r, r + 1.0))
    offs = np.stack([ox.ravel(), oy.ravel()], axis=1)
    n, p = len(grid_px), len(offs)
    pix = (grid_px[:, None, :] + offs[None]).reshape(-1, 2)
    dirs = _rays(cam, pix)
    base = skin.intersect(centre, dirs)
    h = griddata(grid_px, heights, pix, method="linear", fill_value=0.0)
    up = skin.axes[2] if skin.axes[2] @ (centre - skin.origin) > 0 else -skin.axes[2]
    per_mm = -1.0 / np.minimum(dirs @ up, -1e-3)  # ray length per mm of height (the ray runs down)
    imgs = [np.asarray(g, np.float32) for g in grays]

    weight = np.ones(p, np.float32)
    if REFINE_SIGMA_PX is not None:
        weight = np.exp(-0.5 * (offs**2).sum(axis=1) / REFINE_SIGMA_PX**2).astype(np.float32)
    weight /= weight.mean()
    w = np.broadcast_to(weight, (n, p)).astype(np.float32)
    if excluded is not None:  # the wound's and other regions' pixels out of every patch
        hh, ww = excluded.shape
        ix = np.clip(np.rint(pix[:, 0]).astype(int), 0, ww - 1)
        iy = np.clip(np.rint(pix[:, 1]).astype(int), 0, hh - 1)
        w = w * (~excluded[iy, ix]).reshape(n, p).astype(np.float32)
    w = w / np.maximum(w.mean(axis=1, keepdims=True), 1e-6)
    root = np.sqrt(w)

    def sample(img: NDArray[np.float32], xy: F64) -> NDArray[np.float32]:
        mx = xy[:, 0].reshape(n, p).astype(np.float32)
        my = xy[:, 1].reshape(n, p).astype(np.float32)
        vals = cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        vals = (vals - (vals * w).mean(axis=1, keepdims=True)) * root
        norm = np.sqrt(np.sum(vals * vals, axis=1, keepdims=True))
        return np.asarray(vals / np.maximum(norm, 1e-6), np.float32)

    ref = sample(imgs[reference], pix)
    others = [i for i in range(len(rig.cameras)) if i != reference]
    deltas = np.arange(-span_mm / 2, span_mm / 2 + 1e-9, step_mm)
    score = np.zeros((len(deltas), n), np.float32)
    for k, d in enumerate(deltas):
        pts = base - dirs * ((h + d) * per_mm)[:, None]
        seen = [sample(imgs[i], _project(rig.cameras[i], pts)) for i in others]
        for a, va in enumerate(seen):
            score[k] += np.sum(va * ref, axis=1)
            if ALL_PAIRS:
                for vb in seen[a + 1 :]:
                    score[k] += np.sum(va * vb, axis=1)
    best = np.argmax(score, axis=0)
    cols = np.arange(n)
    b = np.clip(best, 1, len(deltas) - 2)
    s0, s1, s2 = score[b - 1, cols], score[b, cols], score[b + 1, cols]
    denom = s0 - 2 * s1 + s2
    shift = np.where(np.abs(denom) > 1e-9, 0.5 * (s0 - s2) / np.where(denom == 0, 1, denom), 0.0)
    delta = deltas[b] + np.clip(shift, -1, 1) * step_mm
    inside = (best > 0) & (best < len(deltas) - 1)
    if REFINE_CLIP:
        return np.asarray(heights + np.where(inside, delta, deltas[best]), np.float64)
    return np.asarray(heights + np.where(inside, delta, 0.0), np.float64)


def _skin_order(points: F64, quadratic: HeightField) -> int:
    """1 (a plane) or 2: whether the quadratic terms of the skin fit to the ring's ``points``
    ((N, 3) mm) are significant (F test at :data:`SKIN_F_P` on the residuals, the points
    counted as independent once per NCC patch: they are correlated over it)."""
    plane = fit_surface(points, order=1)
    n_eff = max(len(points) / max(CORE_PATCH**2 / 4.0, 1.0), 8.0)
    rss1, rss2 = plane.rms_mm**2 * n_eff, quadratic.rms_mm**2 * n_eff
    dof = n_eff - 6
    if dof <= 0 or rss2 <= 0:
        return 2
    f = ((rss1 - rss2) / 3.0) / (rss2 / dof)
    return 2 if f > float(stats.f.isf(SKIN_F_P, 3, dof)) else 1


def _cylinder_skin(points: F64, quadratic: HeightField, span_mm: float) -> HeightField | None:
    """A circular cylinder fitted robustly to ``points`` ((N, 3) mm; Huber on the radial
    residual, started from ``quadratic``'s larger principal curvature), as a quartic height
    field in ``quadratic``'s frame over +-``span_mm`` (sampled on the cylinder, so the quartic
    carries no noise of its own); ``None`` where ``quadratic`` is not one (a plane), is not
    curved, or the fit fails.
    """
    from scipy.optimize import least_squares

    c = quadratic.coeffs
    if len(c) != 6:
        return None
    hess = np.array([[2 * c[3], c[4]], [c[4], 2 * c[5]]])
    vals, vecs = np.linalg.eigh(hess)
    k = int(np.argmax(np.abs(vals)))
    kappa = float(vals[k])
    if abs(kappa) < 1e-4:
        return None
    local = (points - quadratic.origin) @ quadratic.axes.T
    # The apex of the quadratic near the centroid, the axis along the flatter direction.
    axis0 = np.array([*vecs[:, 1 - k], 0.0])
    radius0 = 1.0 / abs(kappa)
    centre0 = np.array([0.0, 0.0, float(c[0]) + np.sign(kappa) * radius0])

    def resid(q: F64) -> F64:
        a = q[3:6] / np.linalg.norm(q[3:6])
        d = local - q[:3]
        radial = d - np.outer(d @ a, a)
        return np.asarray(np.linalg.norm(radial, axis=1) - q[6], np.float64)

    q0 = np.concatenate([centre0, axis0, [radius0]])
    scale = max(float(np.sqrt(np.mean(resid(q0) ** 2))), 0.05)
    try:
        fit = least_squares(resid, q0, loss="huber", f_scale=scale, max_nfev=200)
    except (ValueError, np.linalg.LinAlgError):
        return None
    q = fit.x
    if not fit.success or not np.all(np.isfinite(q)) or q[6] <= 0:
        return None
    a = q[3:6] / np.linalg.norm(q[3:6])
    g = np.linspace(-span_mm, span_mm, 41)
    gx, gy = (m.ravel() for m in np.meshgrid(g, g))
    # z on the cylinder's near side (the side the quadratic lies on) along the local z.
    o = np.stack([gx, gy, np.zeros_like(gx)], axis=1) - q[:3]
    ez = np.array([0.0, 0.0, 1.0])
    dz = ez - (ez @ a) * a
    do = o - np.outer(o @ a, a)
    qa = float(dz @ dz)
    qb = 2 * (do @ dz)
    qc = np.sum(do * do, axis=1) - q[6] ** 2
    disc = qb * qb - 4 * qa * qc
    if qa < 1e-9 or (disc < 0).any():
        return None
    roots = np.stack([(-qb - np.sqrt(disc)) / (2 * qa), (-qb + np.sqrt(disc)) / (2 * qa)])
    near = float(np.median(local[:, 2]))
    z = roots[np.argmin(np.abs(roots - near), axis=0), np.arange(len(gx))]
    coeffs = np.linalg.lstsq(_terms(gx, gy, 4), z, rcond=None)[0]
    rms = float(np.sqrt(np.mean(resid(q) ** 2)))
    return HeightField(quadratic.origin, quadratic.axes, np.asarray(coeffs, np.float64), rms)


def region_geometry(
    rig: Rig,
    grays: Sequence[NDArray[np.uint8] | NDArray[np.float32]],
    region: NDArray[np.bool_],
    excluded: NDArray[np.bool_],
    depth_mm: float,
    reference: int = 0,
) -> tuple[float, float, float, float, int, float]:
    """(3-D area mm^2, signed volume mm^3, mean and peak signed elevation mm, points used,
    skin fit rms mm) of one region mask of the reference view (steps 2-4 of the module
    docstring); ``excluded`` pixels (the wound, other regions) are not skin."""
    cam = rig.cameras[reference]
    centre = _camera_centre(cam)
    h, w = region.shape
    r_core = CORE_PATCH // 2 + 1
    core = cv2.dilate(region.astype(np.uint8), _disc(r_core)) > 0
    ring_w = max(RING_PX, int(np.sqrt(region.sum() / np.pi)))
    outer = cv2.dilate(core.astype(np.uint8), _disc(ring_w)) > 0
    inside = np.zeros_like(region)
    inside[PATCH : h - PATCH, PATCH : w - PATCH] = True
    ring = outer & ~core & ~excluded & inside
    coarse = surface_points(rig, grays, _grid(ring, 4), depth_mm, span_mm=60.0, step_mm=0.5,
                            reference=reference)  # fmt: skip
    skin = fit_surface(coarse, order=1)
    ring_px = _grid(ring, 2)
    ring_d = np.linalg.norm(skin.intersect(centre, _rays(cam, ring_px)) - centre, axis=1)
    ring_pts = surface_points(rig, grays, ring_px, ring_d, span_mm=4.0, step_mm=0.1,
                              reference=reference, min_ncc=CORE_NCC,
                              patch=RING_PATCH or CORE_PATCH)  # fmt: skip
    skin = fit_surface(ring_pts, order=2)
    order = 2
    if SKIN_ORDER == "auto":
        order = _skin_order(ring_pts, skin)
        if order == 1:
            skin = fit_surface(ring_pts, order=1)
    if order == 2 and SKIN_CYLINDER:
        span = float(np.abs((ring_pts - skin.origin) @ skin.axes[:2].T).max())
        cyl = _cylinder_skin(ring_pts, skin, span)
        if cyl is not None:
            skin = cyl
    core_px = _grid(core & ~excluded & inside, 2)
    if len(core_px) == 0:
        raise AreaError("the infected region lies at the edge of the view")
    base = skin.intersect(centre, _rays(cam, core_px))
    pts = surface_points(rig, grays, core_px, np.linalg.norm(base - centre, axis=1),
                         span_mm=2 * BAND_MM, step_mm=0.1, reference=reference,
                         min_ncc=CORE_NCC, keep_all=True, patch=CORE_PATCH)  # fmt: skip
    ok = ~np.isnan(pts[:, 0])
    if ok.sum() < max(4, len(core_px) // 3):
        raise AreaError("too few points matched over the infected region")
    heights = _height(skin, pts[ok], centre)
    if not ok.all():  # a failed match takes its matched neighbours' height (linear, nearest)
        missing = core_px[~ok]
        fill = griddata(core_px[ok], heights, missing, method="linear")
        near = griddata(core_px[ok], heights, missing, method="nearest")
        all_h = np.empty(len(core_px))
        all_h[ok], all_h[~ok] = heights, np.where(np.isnan(fill), near, fill)
    else:
        all_h = heights
    # The ring goes through the same surface-guided passes, and the skin is re-levelled on
    # it (a quadratic in the pixel coordinates of the ring's residual heights), so the region
    # and its surroundings are measured alike.
    ring_sub = _grid(ring, RELEVEL_STEP)
    grid = np.vstack([core_px, ring_sub])
    h_all = np.concatenate([all_h, np.zeros(len(ring_sub))])
    steps = REFINE_STEPS or ((1.2, 0.05),) * REFINE_PASSES
    n_core, mid = len(core_px), core_px.mean(axis=0)
    unit = max(float(np.abs(ring_sub - mid).max()), 1.0)

    def quad(px: F64) -> F64:
        k = min(RELEVEL_ORDER, order)
        if k == 0:
            return np.ones((len(px), 1))
        return _terms((px[:, 0] - mid[0]) / unit, (px[:, 1] - mid[1]) / unit, k)

    ring_terms, core_terms = quad(ring_sub), quad(core_px)
    gap = cv2.distanceTransform((~region).astype(np.uint8), cv2.DIST_L2, 5)
    gap_core = gap[core_px[:, 1].astype(int), core_px[:, 0].astype(int)]
    pinned = gap_core > PIN_PX if PIN_PX is not None else np.zeros(n_core, bool)
    start = h_all.copy()
    refs = [reference] + [k for k in range(len(rig.cameras)) if k != reference] * REFERENCES_ALL
    per_ref = []
    points3d = skin.intersect(centre, _rays(cam, grid))
    for ref in refs:
        # Another camera as the reference: the same skin points, seen from it.
        at = grid if ref == reference else _project(rig.cameras[ref], points3d)
        h_all = start.copy()
        for span, step in steps:
            if pinned.any():  # the skin outside the region at the ring's level
                coef = np.linalg.lstsq(ring_terms, h_all[n_core:], rcond=None)[0]
                h_all[:n_core][pinned] = (core_terms @ coef)[pinned]
            h_all = _refine(rig, grays, ref, skin, at, h_all, span, step,
                            excluded if MASK_EXCLUDED and ref == reference else None)  # fmt: skip
        coef = np.linalg.lstsq(ring_terms, h_all[n_core:], rcond=None)[0]
        per_ref.append(h_all[:n_core] - core_terms @ coef)
    stack = np.stack(per_ref)
    all_h = np.median(stack, axis=0) if REFERENCE_COMBINE == "median" else stack.mean(axis=0)
    heights = all_h[ok]
    cells = _pixel_areas(skin, centre, cam, core_px, 1.0)
    counted = gap_core <= INTEGRATE_PX
    volume = float(np.sum((all_h * cells)[counted]))
    ys, xs = np.nonzero(region)
    pixels = np.stack([xs, ys], axis=1).astype(np.float64)
    area = float(_pixel_areas(skin, centre, cam, pixels, 0.5).sum())
    on = region[core_px[ok, 1].astype(int), core_px[ok, 0].astype(int)]
    inner = heights[on] if on.any() else heights
    sign = 1.0 if volume >= 0 else -1.0
    peak = sign * float(np.percentile(sign * inner, 95))
    return area, volume, volume / area, peak, int(len(ring_pts) + ok.sum()), skin.rms_mm


def measure_regions(
    rig: Rig,
    images: Sequence[NDArray[np.uint8]],
    wound_mask: NDArray[np.bool_],
    distance_mm: float,
    reference: int = 0,
    grade_method: GradeMethod = "colour+volume",
    min_area_mm2: float = 4.0,
    photo: NDArray[np.uint8] | None = None,
) -> list[RegionGeometry]:
    """The infected regions around ``wound_mask`` (reference view) with their 3-D area,
    volume and grade, worst first (see the module docstring). ``distance_mm`` is the laser
    distance. ``photo`` ((H, W, 3) uint8 BGR, default ``images[reference]``): the reference
    view the regions' colour is read from, e.g. normalised on the visit's colour reference
    (:func:`shared.wound.colour.normalise_visit`); the views are matched as given. A region
    whose skin cannot be matched raises :class:`AreaError`."""
    if len(images) != len(rig.cameras):
        raise AreaError(f"the rig has {len(rig.cameras)} cameras, got {len(images)} images")
    cam = rig.cameras[reference]
    f = float(np.sqrt(cam.camera_matrix[0, 0] * cam.camera_matrix[1, 1]))
    px_per_mm = f / distance_mm
    photo = images[reference] if photo is None else photo
    found = colour.infected_region_masks(photo, wound_mask, px_per_mm, min_area_mm2)
    if not found:
        return []
    masks = half_max_masks(photo, wound_mask, px_per_mm, [m for _, m in found])
    # Matched on the red channel: erythema (haemoglobin absorbing green and blue) changes it
    # least, so the region's rim, at the skin's height, does not dominate the patches there.
    # Blurred a little: the skin's finest texture (pores, ~0.6-1.5 mm) is near the pixel
    # pitch at these distances, aliased differently in each view, and biased the matches
    # towards the fitted skin (a swelling's volume came out ~20 % low without it).
    grays = [match_image(g) for g in images]
    laser_point = rig.laser_origin + distance_mm * rig.laser_direction
    depth = float(np.linalg.norm(laser_point - _camera_centre(cam)))
    cores = [cv2.dilate(m.astype(np.uint8), _disc(PATCH // 2)) > 0 for m in masks]
    out = []
    for k, ((region, _), m) in enumerate(zip(found, masks, strict=True)):
        excluded = wound_mask.copy()
        for j, c in enumerate(cores):
            if j != k:
                excluded |= c
        area, volume, mean, peak, used, rms = region_geometry(
            rig, grays, m, excluded, depth, reference
        )
        kind = "flat" if abs(mean) < FLAT_MM else "raised" if volume > 0 else "sunken"
        g_vol = volume_grade(volume)
        out.append(
            RegionGeometry(
                colour=region,
                area_3d_mm2=area,
                volume_mm3=abs(volume),
                mean_elevation_mm=mean,
                peak_elevation_mm=peak,
                kind=kind,
                grade=grade(region.grade, volume, grade_method),
                grade_colour=region.grade,
                grade_volume=g_vol,
                grade_method=grade_method,
                surface_points=used,
                skin_rms_mm=rms,
            )
        )
    return sorted(out, key=lambda r: (-r.grade, -r.area_3d_mm2))


def summary(
    regions: Sequence[RegionGeometry], ring_grade: int, grade_method: GradeMethod = "colour+volume"
) -> dict[str, Any]:
    """The whole: summed 3-D area and volume, and the worst grade (regions' and the
    periwound ring's colour grade)."""
    return {
        "grade": max([ring_grade, *[r.grade for r in regions]]),
        "grade_method": grade_method,
        "regions": len(regions),
        "infected_area_3d_mm2": float(sum(r.area_3d_mm2 for r in regions)),
        "infected_volume_mm3": float(sum(r.volume_mm3 for r in regions)),
    }
