"""Temporal denoising of a camera's 8-bit planes (the seed's "device noise reduction filters").

A motion-adaptive recursive filter: per pixel, the output is a blend of the current picture
and the previous *output* (the filter's state),

    out = cur + w (state - cur),

the weight ``w`` of the past falling with how much the pixel changed, ``d = cur - state``,
against the sensor's noise level ``sigma`` (8-bit levels). The default method (``temporal``)
takes the local Wiener weight ``w = strength * sigma^2 / (sigma^2 + 3 D^2)``, where ``D^2 =
max(e - 2 sigma^2, 0)`` estimates the squared change beyond the noise, ``e`` the 3x3 mean of
``d^2`` (or the pixel's own ``d^2 / 3`` where larger: a fine detail that moved). Where the
picture only differs by noise, ``D`` is mostly 0 and the blend averages it away: at
``strength`` 0.8 and full weight a static pixel's noise variance would fall to ``(1 - w) /
(1 + w) = 1/9`` (std /3) once settled; the noise in ``e`` lowers the weight here and there,
and the std of a still noisy picture falls by ~1.7x (the tests). Where something moved,
``D^2 >> sigma^2``, the weight falls towards 0 and the current pixel goes out nearly as it
is: no ghosting, no trails behind a moving edge (a change within a few sigma is still
partly averaged: ``telemed bench denoise`` measures the cost inside the moving region).
``sigma`` is estimated from the pictures themselves (the interpolated median of ``|cur -
prev|`` between consecutive input pictures, ``0.6745 sqrt(2) sigma`` where at least half
the scene is still, smoothed over pictures), or given.

A scene cut (the mean absolute difference of the luma against the previous input above
``max(cut_levels, 4 sigma)``) resets the state: the picture goes out as it is. So does
:meth:`TemporalDenoiser.reset` (a source restarting). The state is kept in float32, so the
8-bit rounding does not accumulate.

Methods (:data:`VARIANTS`; ``temporal`` the default, chosen in ``telemed bench denoise``
for the best PSNR inside the moving region at a whole-picture PSNR close to the best):

``temporal``
    The local Wiener weight above.
``temporal-ramp``
    A linear ramp: full blend where the 3x3 mean of ``|d|`` is below ``1.3 sigma``, none
    above ``2.6 sigma`` (the best whole-picture PSNR on still scenes, 1-5 dB worse than
    ``temporal`` where the picture moves).
``temporal-pixel``
    The ramp on the pixel's own ``|d|`` (``2 sigma`` .. ``4 sigma``).

The planes are filtered independently (Y, U, V each with its own noise level); the kernel
is compiled with numba (``cache=True``, ``nogil``: it runs in the daemon's threads) like
the de-interlacer's (:mod:`shared.vision.adaptive`).

Note for the composite coder: the exact-ROI (lossless) layer codes the planes it is
handed, so with the denoise stage on, the "exact" ROI is exact with respect to the
*denoised* picture, not the sensor's.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError

U8 = NDArray[np.uint8]
F32 = NDArray[np.float32]

DEFAULT_METHOD = "temporal"


@dataclass(frozen=True)
class Variant:
    """One method's motion measure and its thresholds (``sigma``: the noise std, levels).

    Attributes
    ----------
    mode : str
        ``wiener``: the weight ``strength * sigma^2 / (sigma^2 + gain D^2)``, ``D^2 = max(e -
        k_lo sigma^2, 0)`` the change beyond the noise, ``e`` the 3x3 mean of ``d^2``
        (``d = cur - state``) or the pixel's own ``d^2 / k_hi`` where larger (a fine detail
        that moved); ``ramp``: full blend below ``k_lo sigma``, none above ``k_hi sigma``,
        linear between, on the 3x3 mean of ``|d|``; ``pixel``: the ramp on ``|d|`` itself.
    k_lo, k_hi : float
        The thresholds (see ``mode``).
    gain : float
        ``wiener``: ``D^2`` counts ``gain`` times (the weight falls faster with the change).
    """

    mode: str
    k_lo: float
    k_hi: float
    gain: float = 1.0


_MODES = {"wiener": 0, "ramp": 1, "pixel": 2}
#: The methods tried, by name (see the module docstring; ``telemed bench denoise``).
VARIANTS: dict[str, Variant] = {
    "temporal": Variant("wiener", k_lo=2.0, k_hi=3.0, gain=3.0),
    "temporal-ramp": Variant("ramp", k_lo=1.3, k_hi=2.6),
    "temporal-pixel": Variant("pixel", k_lo=2.0, k_hi=4.0),
}
METHODS = tuple(VARIANTS)
#: The noise level below which a plane is taken as noise-free, 8-bit levels.
SIGMA_FLOOR = 0.25
#: Weight of a new noise estimate in the running one.
SIGMA_UPDATE = 0.3


class DenoiseError(InputError):
    """Planes or an option the temporal denoiser cannot take."""


_F = np.float32


@numba.njit(cache=True, nogil=True, error_model="numpy", fastmath={"nnan", "ninf", "nsz"})
def _filter_plane(  # noqa: PLR0913 - the planes, the scratch rows and the thresholds
    cur: U8,
    state: F32,
    out: U8,
    diff: F32,
    col: F32,
    mode: int,
    strength: np.float32,
    a: np.float32,
    b: np.float32,
    c: np.float32,
) -> None:  # pragma: no cover - compiled; exercised through TemporalDenoiser
    """One plane: ``state`` (float32, updated in place) blended with ``cur`` into ``out``.

    ``diff`` (h, w) and ``col`` (w + 2) are scratch. numba's ``numpy`` error model: no
    zero-division check (``b > 0`` always), so the Wiener division vectorises (2x faster).
    The weight of ``state``, by ``mode``:

    0 (``wiener``): ``strength * b / (b + max(e - a, 0))`` (``b``: sigma^2 / gain),
      ``e = max(3x3 mean of d^2, d^2 / c)`` (``d = cur - state``; edges replicated);
    1 (``ramp``): ``strength * clip((b - m) * c, 0, 1)``, ``m`` the 3x3 mean of ``|d|``;
    2 (``pixel``): the same ramp on the pixel's own ``|d|``.
    """
    h, w = cur.shape
    for y in range(h):
        for x in range(w):
            d = _F(cur[y, x]) - state[y, x]
            diff[y, x] = d * d if mode == 0 else abs(d)
    ninth = _F(1.0 / 9.0)
    for y in range(h):
        ym = y - 1 if y > 0 else 0
        yp = y + 1 if y < h - 1 else h - 1
        for x in range(w):
            col[x + 1] = diff[ym, x] + diff[y, x] + diff[yp, x]
        col[0] = col[1]
        col[w + 1] = col[w]
        if mode == 0:
            for x in range(w):
                m = max((col[x] + col[x + 1] + col[x + 2]) * ninth, diff[y, x] * c)
                wgt = strength * b / (b + max(m - a, _F(0)))
                v = _F(cur[y, x]) + wgt * (state[y, x] - _F(cur[y, x]))
                state[y, x] = v
                out[y, x] = np.uint8(min(max(v + _F(0.5), _F(0)), _F(255)))
        elif mode == 1:
            for x in range(w):
                m = (col[x] + col[x + 1] + col[x + 2]) * ninth
                wgt = strength * min(max((b - m) * c, _F(0)), _F(1))
                v = _F(cur[y, x]) + wgt * (state[y, x] - _F(cur[y, x]))
                state[y, x] = v
                out[y, x] = np.uint8(min(max(v + _F(0.5), _F(0)), _F(255)))
        else:
            for x in range(w):
                wgt = strength * min(max((b - diff[y, x]) * c, _F(0)), _F(1))
                v = _F(cur[y, x]) + wgt * (state[y, x] - _F(cur[y, x]))
                state[y, x] = v
                out[y, x] = np.uint8(min(max(v + _F(0.5), _F(0)), _F(255)))


def noise_sigma(cur: U8, prev: U8, step: int = 2) -> tuple[float, float]:
    """(noise level, mean absolute difference) of two consecutive pictures of a plane.

    Parameters
    ----------
    cur, prev : (H, W) uint8
        The same camera's plane at two consecutive moments.
    step : int
        Every ``step``-th row and column is looked at.

    Returns
    -------
    sigma : float
        The interpolated median of ``|cur - prev|`` (8-bit values taken as uniform over
        their unit interval) over ``0.6745 sqrt(2)``: the sensor's noise std, 8-bit levels,
        where at least half the picture is still.
    mad : float
        The mean of ``|cur - prev|``, levels (the scene-cut test).
    """
    a = cur[::step, ::step].astype(np.int16)
    b = prev[::step, ::step].astype(np.int16)
    d = np.abs(a - b).ravel()
    counts = np.bincount(d, minlength=256).astype(np.float64)
    half = d.size / 2.0
    below = np.cumsum(counts) - counts
    k = int(np.searchsorted(np.cumsum(counts), half))
    lo_edge, width = (0.0, 0.5) if k == 0 else (k - 0.5, 1.0)
    median = lo_edge + width * (half - below[k]) / max(counts[k], 1.0)
    return median / (0.6745 * np.sqrt(2.0)), float(d.mean())


def _check(planes: Sequence[U8]) -> list[U8]:
    if not isinstance(planes, (tuple, list)) or not 1 <= len(planes) <= 4:
        raise DenoiseError("planes must be a tuple or list of 1 to 4 two-dimensional arrays")
    out = []
    for i, p in enumerate(planes):
        if not isinstance(p, np.ndarray) or p.dtype != np.uint8:
            kind = p.dtype if isinstance(p, np.ndarray) else type(p).__name__
            raise DenoiseError(f"plane {i} must be a uint8 array, not {kind}")
        if p.ndim != 2 or p.shape[0] < 1 or p.shape[1] < 1:
            raise DenoiseError(f"plane {i} has shape {p.shape}, not (H >= 1, W >= 1)")
        out.append(np.ascontiguousarray(p))
    return out


class TemporalDenoiser:
    """One camera's temporal denoiser (its state: the previous output and input).

    Parameters
    ----------
    method : str
        One of :data:`METHODS`.
    strength : float
        The blend weight of the previous output where nothing moved, in [0, 1).
    sigma : float, optional
        The noise std per plane, 8-bit levels (default: estimated, per plane).
    cut_levels : float
        A mean absolute luma difference (levels) against the previous input above
        ``max(cut_levels, 4 sigma)`` is a scene cut: the state restarts there.

    Attributes
    ----------
    sigmas : list of float
        The noise level in use per plane (levels; empty before the second picture).
    cuts : int
        Scene cuts seen (and resets for them).
    pictures : int
        Pictures filtered since the last reset.
    """

    def __init__(
        self,
        method: str = DEFAULT_METHOD,
        *,
        strength: float = 0.8,
        sigma: float | None = None,
        cut_levels: float = 20.0,
    ) -> None:
        if method not in VARIANTS:
            raise DenoiseError(
                f"unknown denoise method {method!r}; use one of {', '.join(METHODS)}"
            )
        if not 0.0 <= strength < 1.0:
            raise DenoiseError(f"strength must be in [0, 1), not {strength}")
        if sigma is not None and not (np.isfinite(sigma) and sigma >= 0):
            raise DenoiseError(f"sigma must be a finite level >= 0, not {sigma}")
        if not (np.isfinite(cut_levels) and cut_levels > 0):
            raise DenoiseError(f"cut_levels must be positive, not {cut_levels}")
        self.method = method
        self.variant = VARIANTS[method]
        self.strength = float(strength)
        self.fixed_sigma = sigma
        self.cut_levels = float(cut_levels)
        self.cuts = 0
        self.reset()

    def reset(self) -> None:
        """Forget the past: the next picture goes out as it is and starts the state."""
        self._state: list[F32] = []
        self._prev: list[U8] = []
        self._scratch: list[tuple[F32, F32]] = []
        self.sigmas: list[float] = []
        self.pictures = 0

    def _start(self, planes: list[U8]) -> tuple[U8, ...]:
        self._state = [p.astype(np.float32) for p in planes]
        self._prev = [p.copy() for p in planes]
        self._scratch = [
            (np.empty(p.shape, np.float32), np.empty(p.shape[1] + 2, np.float32)) for p in planes
        ]
        self.sigmas = [] if self.fixed_sigma is None else [self.fixed_sigma] * len(planes)
        self.pictures = 1
        return tuple(p.copy() for p in planes)

    def __call__(self, planes: Sequence[U8]) -> tuple[U8, ...]:
        """Filter one picture.

        Parameters
        ----------
        planes : tuple of (H, W) uint8 arrays
            The picture's planes (Y, U, V of 4:2:0, or any 1-4 planes), each the same shape
            as in the previous picture since the last :meth:`reset`.

        Returns
        -------
        tuple of (H, W) uint8 arrays
            The filtered planes (new arrays; the input is not changed).

        Raises
        ------
        DenoiseError
            Not uint8, not 2-D, or planes whose number or shapes changed without a reset.
        """
        got = _check(planes)
        if not self._state:
            return self._start(got)
        if [p.shape for p in got] != [s.shape for s in self._state]:
            raise DenoiseError(
                f"plane shapes {[p.shape for p in got]} differ from the previous picture's "
                f"{[s.shape for s in self._state]} (reset() first for a new stream)"
            )
        estimates = [noise_sigma(p, q) for p, q in zip(got, self._prev, strict=True)]
        # the cut test against the noise level so far (a cut's own estimate is inflated)
        known = self.sigmas[0] if self.sigmas else estimates[0][0]
        if estimates[0][1] > max(self.cut_levels, 4.0 * known):
            self.cuts += 1
            return self._start(got)
        if self.fixed_sigma is None:
            if self.sigmas:
                self.sigmas = [(1 - SIGMA_UPDATE) * s + SIGMA_UPDATE * e[0]
                               for s, e in zip(self.sigmas, estimates, strict=True)]  # fmt: skip
            else:
                self.sigmas = [e[0] for e in estimates]
        v = self.variant
        mode = _MODES[v.mode]
        out = []
        for i, p in enumerate(got):
            sigma = max(self.sigmas[i], SIGMA_FLOOR)
            if mode == 0:
                a, b, c = v.k_lo * sigma * sigma, sigma * sigma / v.gain, 1.0 / v.k_hi
            else:
                a, b, c = 0.0, v.k_hi * sigma, 1.0 / ((v.k_hi - v.k_lo) * sigma)
            filtered = np.empty_like(p)
            diff, col = self._scratch[i]
            _filter_plane(p, self._state[i], filtered, diff, col, mode, _F(self.strength),
                          _F(a), _F(b), _F(c))  # fmt: skip
            self._prev[i] = p.copy()
            out.append(filtered)
        self.pictures += 1
        return tuple(out)
