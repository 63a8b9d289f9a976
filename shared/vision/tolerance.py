"""Tolerance intervals for the laser distance measured by the four cameras (seed eqs. 20-31).

Each camera i gives an estimate ``h_i`` of the distance (mm) from the rig to the laser spot.
Three ways to turn them into an interval holding the true distance with probability ``c``:

``seed-gamma``
    The seed's model, with its errata fixed (SEED-NOTES): the ``h_i`` are Gamma(alpha, beta),
    so their mean is Gamma(n alpha, beta / n) (eqs. 23-25, n = 4 in the seed); the method of
    moments (26)-(27) gives ``beta = S^2 / hbar`` and ``alpha = hbar^2 / S^2`` (the seed's
    (29) is inverted) and the density in (31) is normalised by ``(beta/4)^(4 alpha)``. The
    interval is equal-tailed (default) or the shortest one of probability ``c``. It plugs in an
    ``S`` estimated from only ``n`` samples, so it covers the truth less often than ``c``
    (about 92 % at nominal 99 % with four cameras).
``student-t``
    The classical small-sample interval ``hbar +- t_{(1+c)/2, n-1} S / sqrt(n)``: its coverage
    is right for Gaussian errors, but the width pays for not knowing the spread.
``calibrated`` (the default)
    Uses what calibration measured: per camera and per calibrated depth, the bias and spread of
    the camera's error over many captures at known distances (:class:`ErrorModel`). The live
    estimates are bias-corrected and combined with inverse-variance weights; the interval is
    the combined estimate +- ``z_{(1+c)/2}`` times its known standard deviation. Four live
    samples then need not estimate the spread themselves.

All distances are in millimetres; ``confidence`` is a fraction in (0, 1).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import optimize, stats

from shared.errors import InputError

IntervalKind = Literal["equal-tailed", "shortest"]
METHODS = ("calibrated", "seed-gamma", "student-t")


class ToleranceError(InputError):
    """The estimates or the error model cannot give an interval (the message says why)."""


@dataclass(frozen=True)
class Interval:
    """A tolerance interval for the distance.

    Attributes
    ----------
    estimate_mm : float
        The point estimate (mean of the cameras, or the calibrated combination).
    low_mm, high_mm : float
        The interval ``[a, b]``.
    confidence : float
        Its nominal probability ``c``.
    method : str
        ``seed-gamma``, ``seed-gamma-shortest``, ``student-t`` or ``calibrated``.
    """

    estimate_mm: float
    low_mm: float
    high_mm: float
    confidence: float
    method: str

    @property
    def width_mm(self) -> float:
        return self.high_mm - self.low_mm

    def contains(self, distance_mm: float) -> bool:
        return self.low_mm <= distance_mm <= self.high_mm


def _samples(estimates: ArrayLike, minimum: int = 2) -> NDArray[np.float64]:
    h = np.asarray(estimates, dtype=np.float64).ravel()
    if h.size < minimum:
        raise ToleranceError(f"need at least {minimum} camera estimates, got {h.size}")
    if not np.all(np.isfinite(h)):
        raise ToleranceError("camera estimates must be finite numbers")
    if np.any(h <= 0):
        raise ToleranceError("camera estimates must be positive distances (mm)")
    return h


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ToleranceError(f"confidence must be a fraction in (0, 1), got {confidence}")


def gamma_parameters(estimates: ArrayLike) -> tuple[float, float]:
    """Method-of-moments Gamma parameters of the per-camera estimates (seed eqs. 26-29).

    Returns
    -------
    alpha, beta : float
        Shape (dimensionless) and scale (mm): ``beta = S^2 / hbar``, ``alpha = hbar^2 / S^2``,
        with ``S^2`` the sample variance (``n - 1`` in the denominator, as in the seed).
    """
    h = _samples(estimates)
    hbar = float(h.mean())
    s2 = float(h.var(ddof=1))
    if s2 <= 0.0:
        raise ToleranceError(
            "the camera estimates are all equal: the gamma model needs a spread to fit"
        )
    return hbar * hbar / s2, s2 / hbar


def seed_gamma(
    estimates: ArrayLike, confidence: float = 0.99, kind: IntervalKind = "equal-tailed"
) -> Interval:
    """The seed's Gamma tolerance interval (eqs. 30-31, corrected).

    Parameters
    ----------
    estimates : (n,) array_like of float
        Per-camera distance estimates, mm (n >= 2; the seed has n = 4).
    confidence : float
        ``c`` in eq. (30).
    kind : {"equal-tailed", "shortest"}
        Which ``[a, b]`` of probability ``c``: equal tails, or the narrowest.
    """
    _check_confidence(confidence)
    h = _samples(estimates)
    alpha, beta = gamma_parameters(h)
    n = h.size
    mean_dist = stats.gamma(a=n * alpha, scale=beta / n)  # the distribution of hbar (25)
    if kind == "equal-tailed":
        tail = (1.0 - confidence) / 2.0
        low, high = mean_dist.ppf(tail), mean_dist.ppf(1.0 - tail)
        method = "seed-gamma"
    elif kind == "shortest":
        low, high = _shortest(mean_dist, confidence)
        method = "seed-gamma-shortest"
    else:
        raise ToleranceError(f"unknown interval kind {kind!r}")
    return Interval(float(h.mean()), float(low), float(high), confidence, method)


def _shortest(dist: Any, confidence: float) -> tuple[float, float]:
    """The narrowest ``[ppf(p), ppf(p + c)]``: minimise the width over the lower tail ``p``."""

    def width(p: float) -> float:
        return float(dist.ppf(p + confidence) - dist.ppf(p))

    res = optimize.minimize_scalar(
        width, bounds=(0.0, 1.0 - confidence), method="bounded", options={"xatol": 1e-10}
    )
    p = float(res.x)
    return float(dist.ppf(p)), float(dist.ppf(p + confidence))


def student_t(estimates: ArrayLike, confidence: float = 0.99) -> Interval:
    """``hbar +- t S / sqrt(n)`` with ``n - 1`` degrees of freedom."""
    _check_confidence(confidence)
    h = _samples(estimates)
    n = h.size
    half = float(stats.t.ppf((1.0 + confidence) / 2.0, n - 1) * h.std(ddof=1) / np.sqrt(n))
    centre = float(h.mean())
    return Interval(centre, centre - half, centre + half, confidence, "student-t")


@dataclass(frozen=True)
class ErrorModel:
    """Per-camera error of the distance estimate, measured during calibration.

    Attributes
    ----------
    depths_mm : (D,) tuple of float
        The calibrated distances, increasing.
    bias_mm : (D, n) tuple of tuples of float
        Mean error (estimate - truth) of each of the n cameras at each depth.
    sigma_mm : (D, n) tuple of tuples of float
        Standard deviation of each camera's error at each depth (> 0).
    captures : int
        Captures per depth the statistics came from.

    Between calibrated depths, bias and spread are interpolated linearly; outside the range the
    nearest depth's values are used.
    """

    depths_mm: tuple[float, ...]
    bias_mm: tuple[tuple[float, ...], ...]
    sigma_mm: tuple[tuple[float, ...], ...]
    captures: int

    def __post_init__(self) -> None:
        d = np.asarray(self.depths_mm, dtype=np.float64)
        b = np.asarray(self.bias_mm, dtype=np.float64)
        s = np.asarray(self.sigma_mm, dtype=np.float64)
        if d.ndim != 1 or d.size < 1 or np.any(np.diff(d) <= 0):
            raise ToleranceError("error model depths must be a non-empty increasing list")
        if b.ndim != 2 or b.shape[0] != d.size or b.shape[1] < 1 or s.shape != b.shape:
            raise ToleranceError("error model bias and sigma must be (depths x cameras) tables")
        if not (np.all(np.isfinite(b)) and np.all(np.isfinite(s)) and np.all(s > 0)):
            raise ToleranceError("error model values must be finite, with sigma > 0")
        if self.captures < 2:
            raise ToleranceError("error model needs at least 2 captures per depth")

    @property
    def cameras(self) -> int:
        return len(self.bias_mm[0])

    @classmethod
    def fit(cls, depths_mm: Sequence[float], estimates_mm: ArrayLike) -> ErrorModel:
        """Fit from calibration captures.

        Parameters
        ----------
        depths_mm : (D,) sequence of float
            The true distance of each calibration depth, mm.
        estimates_mm : (D, K, n) array_like of float
            K captures at each depth, each with the n cameras' estimates, mm.
        """
        est = np.asarray(estimates_mm, dtype=np.float64)
        d = np.asarray(depths_mm, dtype=np.float64)
        if est.ndim != 3 or est.shape[0] != d.size:
            raise ToleranceError("calibration estimates must be (depths x captures x cameras)")
        if est.shape[1] < 2:
            raise ToleranceError("need at least 2 captures per calibration depth")
        order = np.argsort(d)
        err = est[order] - d[order, None, None]
        return cls(
            depths_mm=tuple(float(x) for x in d[order]),
            bias_mm=tuple(tuple(float(v) for v in row) for row in err.mean(axis=1)),
            sigma_mm=tuple(tuple(float(v) for v in row) for row in err.std(axis=1, ddof=1)),
            captures=int(est.shape[1]),
        )

    def at(self, distance_mm: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Bias and sigma of each camera at ``distance_mm`` (each of shape (n,))."""
        d = np.asarray(self.depths_mm)
        b = np.asarray(self.bias_mm)
        s = np.asarray(self.sigma_mm)
        bias = np.array([np.interp(distance_mm, d, b[:, i]) for i in range(self.cameras)])
        sigma = np.array([np.interp(distance_mm, d, s[:, i]) for i in range(self.cameras)])
        return bias, sigma

    def to_json(self) -> dict[str, Any]:
        return {
            "depths_mm": list(self.depths_mm),
            "bias_mm": [list(r) for r in self.bias_mm],
            "sigma_mm": [list(r) for r in self.sigma_mm],
            "captures": self.captures,
        }

    @classmethod
    def from_json(cls, data: Any) -> ErrorModel:
        """Read the ``error_model`` member of a RIG.json; a bad one is a ToleranceError."""
        if isinstance(data, str):
            data = json.loads(data)
        try:
            return cls(
                depths_mm=tuple(float(x) for x in data["depths_mm"]),
                bias_mm=tuple(tuple(float(v) for v in r) for r in data["bias_mm"]),
                sigma_mm=tuple(tuple(float(v) for v in r) for r in data["sigma_mm"]),
                captures=int(data["captures"]),
            )
        except (KeyError, TypeError, ValueError) as exc:
            if isinstance(exc, ToleranceError):
                raise
            raise ToleranceError(f"error_model is malformed: {exc}") from exc


def calibrated(estimates: ArrayLike, model: ErrorModel, confidence: float = 0.99) -> Interval:
    """The default interval: bias-corrected, inverse-variance weighted, known spread.

    Parameters
    ----------
    estimates : (n,) array_like of float
        The n cameras' estimates, mm, in the model's camera order.
    model : ErrorModel
        What calibration measured.
    confidence : float
        Nominal probability.
    """
    _check_confidence(confidence)
    h = _samples(estimates, minimum=1)
    if h.size != model.cameras:
        raise ToleranceError(
            f"the error model describes {model.cameras} cameras, got {h.size} estimates"
        )
    # Bias and spread depend on the distance, which is what we estimate: two fixed-point
    # steps from the plain mean are plenty (they change slowly with depth).
    centre = float(h.mean())
    for _ in range(2):
        bias, sigma = model.at(centre)
        weights = 1.0 / sigma**2
        centre = float(np.sum(weights * (h - bias)) / np.sum(weights))
    spread = float(1.0 / np.sqrt(np.sum(weights)))
    half = float(stats.norm.ppf((1.0 + confidence) / 2.0)) * spread
    return Interval(centre, centre - half, centre + half, confidence, "calibrated")


def tolerance_interval(
    estimates: ArrayLike,
    confidence: float = 0.99,
    method: str | None = None,
    model: ErrorModel | None = None,
) -> Interval:
    """Dispatch by name. Without ``method``: ``calibrated`` when a model is given, else
    ``student-t`` (which needs none), as the command contract asks."""
    chosen = method or ("calibrated" if model is not None else "student-t")
    if chosen == "calibrated":
        if model is None:
            raise ToleranceError("method 'calibrated' needs the rig's error_model")
        return calibrated(estimates, model, confidence)
    if chosen == "seed-gamma":
        return seed_gamma(estimates, confidence)
    if chosen == "seed-gamma-shortest":
        return seed_gamma(estimates, confidence, kind="shortest")
    if chosen == "student-t":
        return student_t(estimates, confidence)
    raise ToleranceError(
        f"unknown interval method {chosen!r}; use one of calibrated, seed-gamma, "
        "seed-gamma-shortest, student-t"
    )
