"""The ``propagated`` interval: the calibration's own uncertainty carried into the distance.

A rig whose RIG.json has no error model (no spot captures at known depths) still knows how
well it was calibrated: the intrinsics and extrinsics carry standard deviations (OpenCV's
``calibrateCameraExtended`` gives them; RIG.json may state them as
``calibration_uncertainty``; without one, :data:`DEFAULT_UNCERTAINTY` is assumed). Each
camera's distance ``h_i`` (the beam point nearest its ray) then has

- a calibration variance ``c_i = sum_j (dh_i/dtheta_j)^2 sd_j^2`` over the nine parameters
  (common focal scale, principal point x/y, rotation x/y/z, centre x/y/z), derivatives by
  finite differences at the measured pixel;
- a spot-noise variance ``sigma^2 g_i`` with ``g_i = |dh_i/d(u, v)|^2``: ``sigma`` (px, per
  axis) is estimated from the same measurement, from each ray's signed miss of the beam
  (the component of the spot's error perpendicular to the baseline, which leaves ``h_i``
  alone): ``sigma^2 = max(floor^2, sum(m_i^2 - cm_i) / sum(gm_i))`` with ``cm_i``, ``gm_i``
  the miss's calibration variance and noise gain.

A camera whose own miss is beyond the noise the others' misses show (chi-square, 1 dof,
tail below :data:`REJECT_ALPHA` / n, the others' noise two standard errors up) is dropped
and the noise re-estimated without it. The cameras are combined with inverse-variance
weights. When they disagree beyond their
variances (chi-square, ``n - 1`` dof, tail below :data:`REJECT_ALPHA`) and three or more
remain, the one with the largest leave-one-out standardised residual is dropped (a bad spot
or a moved camera). The interval is
``h +- t_nu sqrt(V)``, ``V = 1 / sum w_i``, with Welch-Satterthwaite degrees of freedom
``nu = nu_sigma / f^2``: ``f`` the share of ``V`` due to the estimated noise (the calibration
part counts as known), ``nu_sigma = 2 sigma^4 / Var(sigma^2)`` that estimate's own degrees of
freedom (at most n; fewer where the calibration's share of the misses dominates). Every
function works on ``N`` measurements at once.

Distances in millimetres, pixels in pixels, angles in radians.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray
from scipy import stats

from shared.errors import InputError

Array = NDArray[np.float64]

#: When the cameras' chi-square tail probability is below this, the camera with the largest
#: leave-one-out standardised residual is rejected.
REJECT_ALPHA = 0.001
#: Finite-difference steps: pixel, focal scale, principal point px, rotation rad, centre mm.
_STEPS = (0.01, 1e-4, 0.01, 1e-5, 0.01)


class UncertaintyError(InputError):
    """A malformed ``calibration_uncertainty`` (the message says which field)."""


@dataclass(frozen=True)
class CalibrationUncertainty:
    """Standard deviations of a camera's calibration (each axis independent).

    Attributes
    ----------
    focal_rel : float
        Of the common scale of ``fx``, ``fy`` (fraction; 0.002 = 0.2 %).
    principal_point_px : float
        Of ``cx`` and of ``cy``, pixels, per axis.
    rotation_rad : float
        Of the camera's orientation about each of its axes, radians.
    position_mm : float
        Of each coordinate of the camera centre, mm.
    spot_floor_px : float
        Least spot-noise standard deviation assumed, px per axis (the detector's floor).
    """

    focal_rel: float = 0.002
    principal_point_px: float = 0.3 / np.sqrt(2.0)
    rotation_rad: float = 1e-4 / np.sqrt(3.0)
    position_mm: float = 0.05 / np.sqrt(3.0)
    spot_floor_px: float = 0.03

    def __post_init__(self) -> None:
        for name in ("focal_rel", "principal_point_px", "rotation_rad", "position_mm"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise UncertaintyError(f"calibration_uncertainty.{name} must be >= 0, got {v}")
        if not (np.isfinite(self.spot_floor_px) and self.spot_floor_px > 0):
            raise UncertaintyError("calibration_uncertainty.spot_floor_px must be > 0")

    def sds(self) -> Array:
        """The nine parameters' sds, (9,): focal, cx, cy, rx, ry, rz, Cx, Cy, Cz."""
        return np.array(
            [self.focal_rel]
            + [self.principal_point_px] * 2
            + [self.rotation_rad] * 3
            + [self.position_mm] * 3
        )

    def to_json(self) -> dict[str, float]:
        return {
            "focal_rel": self.focal_rel,
            "principal_point_px": self.principal_point_px,
            "rotation_rad": self.rotation_rad,
            "position_mm": self.position_mm,
            "spot_floor_px": self.spot_floor_px,
        }

    @classmethod
    def from_json(cls, data: Any) -> CalibrationUncertainty:
        if not isinstance(data, dict):
            raise UncertaintyError("calibration_uncertainty must be an object")
        unknown = set(data) - set(cls().to_json())
        if unknown:
            raise UncertaintyError(f"calibration_uncertainty has unknown keys {sorted(unknown)}")
        try:
            return cls(**{k: float(v) for k, v in data.items()})
        except (TypeError, ValueError) as exc:
            raise UncertaintyError(f"calibration_uncertainty must hold numbers: {exc}") from exc


#: Assumed when RIG.json states none: the calibration quality of issue 18 (|pp| ~0.3 px,
#: |rotation| ~1e-4 rad, |position| ~0.05 mm, focal 0.2 %), split evenly over the axes.
DEFAULT_UNCERTAINTY = CalibrationUncertainty()


def _rays(k: Array, dist: Array, r: Array, pixels: Array) -> Array:  # (N, 3) unit world directions
    uv = np.asarray(pixels, np.float64).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    xn = cv2.undistortPoints(uv, k, dist, criteria=crit).reshape(-1, 2)
    cam = np.concatenate([xn, np.ones((len(xn), 1))], axis=1) @ r
    return np.asarray(cam / np.linalg.norm(cam, axis=1, keepdims=True), np.float64)


def beam_terms(centre: Array, rays: Array, u0: Array, c0: Array) -> tuple[Array, Array, Array]:
    """Closest approach of N rays from one centre to the beam.

    Parameters
    ----------
    centre : (3,) ndarray
        Camera centre, mm.
    rays : (N, 3) ndarray
        Unit ray directions.
    u0, c0 : (3,) ndarray
        Unit beam direction and laser origin, mm.

    Returns
    -------
    s, t, miss : (N,) ndarrays
        Distance along the beam (mm), along the ray (mm), and the signed miss (mm, along
        ``u0 x ray``; positive when the beam passes on that side of the ray).
    """
    w = c0 - centre
    b = rays @ u0
    denom = np.maximum(1.0 - b * b, 1e-300)
    d = float(w @ u0)
    e = rays @ w
    s = (b * e - d) / denom
    t = (e - b * d) / denom
    n = np.cross(u0, rays)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    gap = (c0 + s[:, None] * u0[None]) - (centre[None] + t[:, None] * rays)
    return s, t, np.sum(gap * n, axis=1)


@dataclass(frozen=True)
class CameraTerms:
    """One camera's distance and its uncertainty terms for N measurements (each (N,)).

    Attributes
    ----------
    h_mm, miss_mm : ndarray
        Distance along the beam to its point nearest the ray; the ray's signed miss.
    cal_var_mm2, miss_cal_var_mm2 : ndarray
        Their variances from the calibration's uncertainty, mm^2.
    gain_mm2, miss_gain_mm2 : ndarray
        Their variances per unit spot noise (px^2 per axis), mm^2 / px^2.
    """

    h_mm: Array
    miss_mm: Array
    cal_var_mm2: Array
    miss_cal_var_mm2: Array
    gain_mm2: Array
    miss_gain_mm2: Array


def camera_terms(
    camera_matrix: Array,
    dist_coeffs: Array,
    rotation: Array,
    translation: Array,
    laser_direction: Array,
    laser_origin: Array,
    pixels: Array,
    uncertainty: CalibrationUncertainty = DEFAULT_UNCERTAINTY,
) -> CameraTerms:
    """:class:`CameraTerms` of one camera at N spot pixels ((N, 2), px)."""
    k0 = np.asarray(camera_matrix, np.float64)
    dist = np.asarray(dist_coeffs, np.float64).ravel()
    r0 = np.asarray(rotation, np.float64)
    c_0 = -r0.T @ np.asarray(translation, np.float64)
    u0 = np.asarray(laser_direction, np.float64)
    u0 = u0 / np.linalg.norm(u0)
    o = np.asarray(laser_origin, np.float64)
    px = np.asarray(pixels, np.float64).reshape(-1, 2)

    def hm(k: Array, r: Array, c: Array, p: Array) -> tuple[Array, Array]:
        s, _, m = beam_terms(c, _rays(k, dist, r, p), u0, o)
        return s, m

    h, m = hm(k0, r0, c_0, px)
    step_px, step_f, step_pp, step_r, step_c = _STEPS
    sd = uncertainty.sds()
    cal_h = np.zeros_like(h)
    cal_m = np.zeros_like(h)
    for j in range(9):
        k, r, c = k0.copy(), r0, c_0
        if j == 0:
            k[0, 0] *= 1 + step_f
            k[1, 1] *= 1 + step_f
            step = step_f
        elif j <= 2:
            k[j - 1, 2] += step_pp
            step = step_pp
        elif j <= 5:
            rotvec = np.zeros(3)
            rotvec[j - 3] = step_r
            r = cv2.Rodrigues(rotvec)[0] @ r0
            step = step_r
        else:
            c = c_0.copy()
            c[j - 6] += step_c
            step = step_c
        hj, mj = hm(k, r, c, px)
        cal_h += ((hj - h) / step * sd[j]) ** 2
        cal_m += ((mj - m) / step * sd[j]) ** 2
    gain_h = np.zeros_like(h)
    gain_m = np.zeros_like(h)
    for axis in range(2):
        p = px.copy()
        p[:, axis] += step_px
        hj, mj = hm(k0, r0, c_0, p)
        gain_h += ((hj - h) / step_px) ** 2
        gain_m += ((mj - m) / step_px) ** 2
    return CameraTerms(h, m, cal_h, cal_m, gain_h, gain_m)


@dataclass(frozen=True)
class Propagated:
    """The combined estimates of N measurements (each (N,) unless said).

    Attributes
    ----------
    estimate_mm, low_mm, high_mm : ndarray
        The inverse-variance weighted distance and its interval.
    sd_mm : ndarray
        Its standard deviation, mm.
    dof : ndarray
        Welch-Satterthwaite degrees of freedom of the interval's quantile.
    spot_sigma_px : ndarray
        The estimated spot noise, px per axis.
    used : (N, n) ndarray of bool
        Which cameras entered the estimate (False: rejected as an outlier).
    chi2 : ndarray
        ``sum w_i (h_i - h)^2`` over the used cameras (``n_used - 1`` degrees of freedom),
        the weights with the spot noise two standard errors above its estimate.
    chi2_p : ndarray
        Its upper tail probability (small: the cameras disagree beyond their uncertainty).
    """

    estimate_mm: Array
    low_mm: Array
    high_mm: Array
    sd_mm: Array
    dof: Array
    spot_sigma_px: Array
    used: NDArray[np.bool_]
    chi2: Array
    chi2_p: Array


def propagate(
    terms: list[CameraTerms], confidence: float, floor_px: float = DEFAULT_UNCERTAINTY.spot_floor_px
) -> Propagated:
    """Combine n cameras' :class:`CameraTerms` into the ``propagated`` interval.

    Parameters
    ----------
    terms : list of n CameraTerms
        One per camera, each over the same N measurements.
    confidence : float
        Nominal probability of the interval, in (0, 1).
    floor_px : float
        Least spot-noise sd, px.
    """
    if not 0.0 < confidence < 1.0:
        raise UncertaintyError(f"confidence must be a fraction in (0, 1), got {confidence}")
    h = np.stack([t.h_mm for t in terms], axis=1)  # (N, n)
    cal = np.stack([t.cal_var_mm2 for t in terms], axis=1)
    gain = np.stack([t.gain_mm2 for t in terms], axis=1)
    miss = np.stack([t.miss_mm for t in terms], axis=1)
    mcal = np.stack([t.miss_cal_var_mm2 for t in terms], axis=1)
    mgain = np.stack([t.miss_gain_mm2 for t in terms], axis=1)
    n_cam = h.shape[1]
    rows = np.arange(len(h))
    excess = miss**2 - mcal
    sigma2 = np.maximum(floor_px**2, excess.sum(axis=1) / mgain.sum(axis=1))
    used = np.ones(h.shape, dtype=bool)
    if n_cam >= 3:
        # A spot far off across its baseline shows in its own miss: test each camera's miss
        # against the noise the others' misses give (two standard errors up), and drop the
        # worst one, with the noise re-estimated without it.
        g_loo = mgain.sum(axis=1, keepdims=True) - mgain
        s_loo = np.maximum(floor_px**2, (excess.sum(axis=1, keepdims=True) - excess) / g_loo)
        others = mcal[:, None, :] + s_loo[:, :, None] * mgain[:, None, :]
        others[:, np.arange(n_cam), np.arange(n_cam)] = 0.0
        up_loo = s_loo + 2.0 * np.sqrt(2.0 * np.sum(others**2, axis=2)) / g_loo
        p_miss = stats.chi2.sf(miss**2 / (mcal + up_loo * mgain), 1)
        worst = np.argmin(p_miss, axis=1)
        off = p_miss[rows, worst] < REJECT_ALPHA / n_cam
        used[rows[off], worst[off]] = False
        sigma2 = np.where(off, s_loo[rows, worst], sigma2)
        mgain = np.where(used, mgain, 0.0)
        mcal = np.where(used, mcal, 0.0)
    var = cal + sigma2[:, None] * gain
    w = 1.0 / var
    # The noise estimate's own degrees of freedom: 2 sigma^4 / Var(sigma2-hat), each miss
    # contributing Var(m_i^2) = 2 (cm_i + sigma^2 gm_i)^2 (the calibration's share of the
    # misses makes it noisier than n dof).
    mvar = mcal + sigma2[:, None] * mgain
    dof_sigma = sigma2**2 * np.sum(mgain, axis=1) ** 2 / np.sum(mvar**2, axis=1)
    if n_cam >= 3:
        total_w = w.sum(axis=1, keepdims=True)
        total_wh = (w * h).sum(axis=1, keepdims=True)
        loo_w = total_w - w
        loo = (total_wh - w * h) / loo_w
        z = np.abs(h - loo) / np.sqrt(var + 1.0 / loo_w)
        worst = np.argmax(z, axis=1)
        # Only when the cameras jointly disagree (chi-square over all of them) is the worst
        # one dropped: a bad spot or a moved camera, not the tail of the noise.
        # The test's variances take the noise two standard errors above its estimate (an
        # underestimated sigma must not reject good cameras).
        up = sigma2 + 2.0 * np.sqrt(2.0 * np.sum(mvar**2, axis=1)) / np.sum(mgain, axis=1)
        wt = 1.0 / (cal + up[:, None] * gain)
        centre = (wt * h).sum(axis=1, keepdims=True) / wt.sum(axis=1, keepdims=True)
        chi2_all = (wt * (h - centre) ** 2).sum(axis=1)
        reject = (stats.chi2.sf(chi2_all, n_cam - 1) < REJECT_ALPHA) & used.all(axis=1)
        used[np.flatnonzero(reject), worst[reject]] = False
    wu = np.where(used, w, 0.0)
    total = wu.sum(axis=1)
    est = (wu * h).sum(axis=1) / total
    v = 1.0 / total
    noise_share = (wu**2 * sigma2[:, None] * gain).sum(axis=1) * v
    dof = np.clip(dof_sigma / np.maximum(noise_share, 1e-6) ** 2, 1.0, 1e6)
    half = stats.t.ppf((1.0 + confidence) / 2.0, dof) * np.sqrt(v)
    chi2 = (wu * (h - est[:, None]) ** 2).sum(axis=1)
    if n_cam >= 3:
        wtu = np.where(used, wt, 0.0)
        centre_u = (wtu * h).sum(axis=1) / wtu.sum(axis=1)
        chi2 = (wtu * (h - centre_u[:, None]) ** 2).sum(axis=1)
    chi2_p = stats.chi2.sf(chi2, np.maximum(used.sum(axis=1) - 1, 1))
    return Propagated(
        est, est - half, est + half, np.sqrt(v), dof, np.sqrt(sigma2), used, chi2, chi2_p
    )
