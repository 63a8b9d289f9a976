"""Colour analysis of a wound: tissue classes and the redness that signals infection.

Colour is compared in CIELAB (D65; OpenCV's 8-bit encoding converted to L* 0..100 and
signed a*, b*) after an optional white balance on the rig's reference patch, so visits under
different light compare.

Tissue classes inside the wound mask (the usual red / yellow / black scheme):

- necrosis: dark and unsaturated, L* < 40 and chroma sqrt(a*^2 + b*^2) < 15;
- slough: yellow, b* > 20 and hue angle atan2(b*, a*) > 50 degrees;
- granulation: red, a* > 20 and hue angle <= 50 degrees;
- other: what fits none (epithelialising or skin-coloured tissue).

**Infection grade** (our definition, from the seed's "compare the three RGB channels"): the
periwound erythema, i.e. the mean a* of the skin in a ring 2-8 mm around the wound minus that
of the skin 12-24 mm away: grade 0 below 3, 1 from 3, 2 from 8, 3 from 15 (a* units). The
erythema index ``100 log10(R / G)`` of the ring is reported beside it.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError

OTHER, GRANULATION, SLOUGH, NECROSIS = 0, 1, 2, 3
GRADE_STEPS = (3.0, 8.0, 15.0)


class ColourError(InputError):
    """An image or mask the colour analysis cannot take."""


def lab(image: NDArray[np.uint8]) -> NDArray[np.float32]:
    """(H, W, 3) L* (0..100), a*, b* of a BGR image."""
    raw = cv2.cvtColor(image, cv2.COLOR_BGR2LAB).astype(np.float32)
    raw[..., 0] *= 100.0 / 255.0
    raw[..., 1:] -= 128.0
    return raw


def white_balance(image: NDArray[np.uint8], patch: NDArray[np.bool_]) -> NDArray[np.uint8]:
    """Scale each channel so the reference ``patch`` (a white or grey card) comes out neutral."""
    if patch.shape != image.shape[:2] or not patch.any():
        raise ColourError("the reference patch mask must be non-empty and the image's size")
    means = image[patch].reshape(-1, 3).astype(np.float64).mean(axis=0)
    if np.any(means < 1):
        raise ColourError("the reference patch is black: cannot balance")
    gains = means.mean() / means
    return np.asarray(np.clip(np.rint(image * gains), 0, 255), np.uint8)


def tissue_classes(image: NDArray[np.uint8], mask: NDArray[np.bool_]) -> NDArray[np.int8]:
    """Tissue class of every pixel (-1 outside ``mask``)."""
    _check(image, mask)
    c = lab(image)
    l_, a, b = c[..., 0], c[..., 1], c[..., 2]
    hue = np.degrees(np.arctan2(b, a))
    out = np.full(mask.shape, OTHER, np.int8)
    out[(a > 20) & (hue <= 50)] = GRANULATION
    out[(b > 20) & (hue > 50)] = SLOUGH
    out[(l_ < 40) & (np.hypot(a, b) < 15)] = NECROSIS
    out[~mask] = -1
    return out


@dataclass(frozen=True)
class Redness:
    """Periwound erythema (a* difference), its grade 0-3, and the ring's erythema index."""

    delta_a: float
    grade: int
    erythema_index: float


def infection_grade(image: NDArray[np.uint8], mask: NDArray[np.bool_], px_per_mm: float) -> Redness:
    """Grade the redness of the skin around the wound (see the module docstring)."""
    _check(image, mask)
    if not px_per_mm > 0:
        raise ColourError("px_per_mm must be positive")
    outside = (~mask).astype(np.uint8)
    dist_mm = cv2.distanceTransform(outside, cv2.DIST_L2, 5) / px_per_mm
    ring = (dist_mm > 2) & (dist_mm <= 8)
    far = (dist_mm > 12) & (dist_mm <= 24)
    if ring.sum() < 10 or far.sum() < 10:
        raise ColourError("too little skin around the wound in view to grade its redness")
    a = lab(image)[..., 1]
    delta = float(a[ring].mean() - a[far].mean())
    grade = int(np.searchsorted(GRADE_STEPS, delta, side="right"))
    rg = image[ring].astype(np.float64)
    ei = float(np.mean(100 * np.log10(np.maximum(rg[:, 2], 1) / np.maximum(rg[:, 1], 1))))
    return Redness(delta, grade, ei)


def _check(image: NDArray[np.uint8], mask: NDArray[np.bool_]) -> None:
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ColourError("colour analysis needs an 8-bit (H, W, 3) BGR image")
    if mask.dtype != np.bool_ or mask.shape != image.shape[:2]:
        raise ColourError("the wound mask must be a bool array of the image's size")
    if not mask.any():
        raise ColourError("the wound mask is empty")
