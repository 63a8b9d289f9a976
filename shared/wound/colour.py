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

**Infected regions**: the periwound skin (1-12 mm from the wound edge) whose a*, smoothed
over ~1 mm of skin only, exceeds the far skin's median a* by at least 3, split into connected
regions of at least 4 mm^2; each region is graded like the whole (0-3 by its mean excess
a*) and reported with its area (mm^2, in the photograph's plane at the measured distance),
peak excess, how far it reaches from the wound edge, and its bounding box in pixels. Their
area on the skin surface, volume and the grade from colour and volume:
:mod:`shared.wound.volume`.

**A colour reference per visit** (:func:`normalise_visit`): visits are compared by colour, so
each photograph's white balance and exposure are normalised before grading: the image is
taken to linear light (8-bit levels are ``255 x^(1 / GAMMA)``, the sensor's and roughly
sRGB's encoding), each channel scaled so a reference comes out at its known colour, and
re-encoded. The reference is a printed grey card in the scene when one is seen (its colour
under the reference light, :data:`CARD_BGR`), else the far skin 12-24 mm from the wound (to
:data:`SKIN_BGR`, or the patient's own far skin at the first visit: pass it as ``target``).
A light's colour and an exposure change are per-channel gains on the skin's reflectance, so
in linear light one gain per channel undoes them (up to clipping, the ambient floor and noise);
the far skin works when it does not itself change between visits (it is outside the
erythema), the card also when it does. ``telemed bench wound`` measures how much either
steadies the redness grade across simulated colour temperatures and exposures.

Tissue classes by these colour rules are the fallback and the simulator's reference; the
visit report uses the trained classifier of :mod:`shared.wound.tissue`.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError

OTHER, GRANULATION, SLOUGH, NECROSIS = 0, 1, 2, 3
GRADE_STEPS = (3.0, 8.0, 15.0)
#: The camera's encoding: 8-bit level = 255 x linear^(1 / GAMMA).
GAMMA = 2.2
#: The printed grey card's 8-bit BGR under the reference light (white, the photograph's
#: exposure): the simulator's card (linear reflectance 0.45) at its photograph exposure.
CARD_BGR = (169.0, 169.0, 169.0)
#: The far skin's 8-bit BGR under the reference light, when the patient's own is not known:
#: the simulator's skin at its photograph exposure (a light skin tone).
SKIN_BGR = (164.0, 180.0, 214.0)
#: Where the far skin is, mm from the wound's edge.
FAR_MM = (12.0, 24.0)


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


def to_linear(image: NDArray[np.uint8]) -> NDArray[np.float64]:
    """(H, W, 3) linear light 0..1 of an 8-bit image (the inverse of :data:`GAMMA`)."""
    return np.asarray((image.astype(np.float64) / 255.0) ** GAMMA, np.float64)


def from_linear(linear: NDArray[np.float64]) -> NDArray[np.uint8]:
    """8-bit levels of (..., 3) linear light (clipped to 0..1)."""
    out = 255.0 * np.clip(linear, 0.0, 1.0) ** (1.0 / GAMMA)
    return np.asarray(np.clip(np.rint(out), 0, 255), np.uint8)


def normalise(
    image: NDArray[np.uint8],
    reference: NDArray[np.bool_],
    target_bgr: tuple[float, float, float],
) -> tuple[NDArray[np.uint8], NDArray[np.float64]]:
    """White balance and exposure in one: scale each channel of ``image`` (8-bit BGR, (H, W,
    3)) in linear light so the mean of the ``reference`` pixels ((H, W) bool) comes out at
    ``target_bgr`` (8-bit levels). Returns the normalised image and the (3,) linear gains."""
    if reference.shape != image.shape[:2] or not reference.any():
        raise ColourError("the colour reference mask must be non-empty and the image's size")
    lin = to_linear(image)
    means = lin[reference].mean(axis=0)
    if np.any(means < 1e-4):
        raise ColourError("the colour reference is black: cannot normalise")
    want = (np.asarray(target_bgr, np.float64) / 255.0) ** GAMMA
    gains = want / means
    return from_linear(lin * gains), np.asarray(gains, np.float64)


@dataclass(frozen=True)
class Normalisation:
    """How a visit's photograph was normalised: the reference used (``card`` or
    ``far-skin``), its 8-bit target colour (BGR) and the linear per-channel gains (BGR)."""

    reference: str
    target_bgr: tuple[float, float, float]
    gains: tuple[float, float, float]

    def to_json(self) -> dict[str, object]:
        return {
            "reference": self.reference,
            "target_bgr": [round(v, 1) for v in self.target_bgr],
            "gains": [round(v, 4) for v in self.gains],
        }


def normalise_visit(
    image: NDArray[np.uint8],
    wound_mask: NDArray[np.bool_],
    px_per_mm: float,
    card_mask: NDArray[np.bool_] | None = None,
    target: tuple[float, float, float] | None = None,
) -> tuple[NDArray[np.uint8], Normalisation]:
    """The visit's photograph (8-bit BGR, (H, W, 3)) normalised on its colour reference (see
    the module docstring): the grey card where ``card_mask`` ((H, W) bool) has pixels (to
    ``target`` or :data:`CARD_BGR`), else the skin :data:`FAR_MM` from ``wound_mask``'s edge
    (to ``target`` or :data:`SKIN_BGR`). ``px_per_mm``: the photograph's scale at the skin."""
    _check(image, wound_mask)
    if card_mask is not None and card_mask.any():
        # the card's rim mixes with the skin: its core only
        core = cv2.erode(card_mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        reference, kind = (core if core.sum() >= 10 else card_mask), "card"
        want = target or CARD_BGR
    else:
        if not px_per_mm > 0:
            raise ColourError("px_per_mm must be positive")
        dist_px = cv2.distanceTransform((~wound_mask).astype(np.uint8), cv2.DIST_L2, 5)
        dist_mm = np.asarray(dist_px, np.float64) / px_per_mm
        reference = (dist_mm > FAR_MM[0]) & (dist_mm <= FAR_MM[1])
        if card_mask is not None:
            reference &= ~card_mask
        if reference.sum() < 10:
            raise ColourError("too little far skin in view to normalise the colour on")
        kind, want = "far-skin", target or SKIN_BGR
    out, gains = normalise(image, reference, want)
    g = (float(gains[0]), float(gains[1]), float(gains[2]))
    w = (float(want[0]), float(want[1]), float(want[2]))
    return out, Normalisation(kind, w, g)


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


@dataclass(frozen=True)
class InfectedRegion:
    """One red region of periwound skin (see the module docstring)."""

    grade: int
    area_mm2: float
    mean_delta_a: float
    peak_delta_a: float
    reach_mm: float
    bbox: tuple[int, int, int, int]  # x, y, width, height, pixels

    def to_json(self) -> dict[str, object]:
        return {
            "grade": self.grade,
            "area_mm2": round(self.area_mm2, 2),
            "mean_delta_a": round(self.mean_delta_a, 2),
            "peak_delta_a": round(self.peak_delta_a, 2),
            "reach_mm": round(self.reach_mm, 2),
            "bbox": list(self.bbox),
        }


def infected_regions(
    image: NDArray[np.uint8],
    mask: NDArray[np.bool_],
    px_per_mm: float,
    min_area_mm2: float = 4.0,
) -> list[InfectedRegion]:
    """Each red region around the wound, graded, worst first (see the module docstring)."""
    return [r for r, _ in infected_region_masks(image, mask, px_per_mm, min_area_mm2)]


def infected_region_masks(
    image: NDArray[np.uint8],
    mask: NDArray[np.bool_],
    px_per_mm: float,
    min_area_mm2: float = 4.0,
) -> list[tuple[InfectedRegion, NDArray[np.bool_]]]:
    """:func:`infected_regions` with each region's pixels (bool mask), same order."""
    _check(image, mask)
    if not px_per_mm > 0:
        raise ColourError("px_per_mm must be positive")
    dist_mm = cv2.distanceTransform((~mask).astype(np.uint8), cv2.DIST_L2, 5) / px_per_mm
    zone = (dist_mm > 1) & (dist_mm <= 12)
    far = (dist_mm > 12) & (dist_mm <= 24)
    if far.sum() < 10:
        raise ColourError("too little skin around the wound in view to grade its redness")
    a = lab(image)[..., 1]
    # Smooth over skin only (normalised convolution): the red wound bed must not bleed out.
    skin = (dist_mm > 1).astype(np.float32)
    sigma = max(0.5, px_per_mm)
    weight = cv2.GaussianBlur(skin, (0, 0), sigma)
    smooth = cv2.GaussianBlur(a * skin, (0, 0), sigma) / np.maximum(weight, 1e-6)
    excess = smooth - float(np.median(a[far]))
    red = (zone & (excess >= GRADE_STEPS[0])).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(red, connectivity=8)
    out = []
    for i in range(1, n):
        area = stats[i, cv2.CC_STAT_AREA] / px_per_mm**2
        if area < min_area_mm2:
            continue
        pixels = labels == i
        values = excess[pixels]
        mean = float(values.mean())
        box = tuple(int(v) for v in stats[i, :4])
        region = InfectedRegion(
            grade=int(np.searchsorted(GRADE_STEPS, mean, side="right")),
            area_mm2=float(area),
            mean_delta_a=mean,
            peak_delta_a=float(np.percentile(values, 95)),
            reach_mm=float(dist_mm[pixels].max()),
            bbox=(box[0], box[1], box[2], box[3]),
        )
        out.append((region, pixels))
    return sorted(out, key=lambda r: (-r[0].grade, -r[0].area_mm2))


def _check(image: NDArray[np.uint8], mask: NDArray[np.bool_]) -> None:
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise ColourError("colour analysis needs an 8-bit (H, W, 3) BGR image")
    if mask.dtype != np.bool_ or mask.shape != image.shape[:2]:
        raise ColourError("the wound mask must be a bool array of the image's size")
    if not mask.any():
        raise ColourError("the wound mask is empty")
