"""Finding the laser spot in a camera image, to sub-pixel precision (seed section 3.3).

The spot is red (the rig's laser): its evidence is the *redness* ``R - max(G, B)``, which
white specular highlights (all channels high) keep low. Skin is itself reddish, so the spot
is what stands *above the local redness*: a white top-hat (the map minus its morphological
opening by a disk larger than the spot) removes the slowly varying skin. The result is
smoothed, the strongest blob taken, and the centre is the contrast-weighted centroid over the
pixels above half the peak. The detector refuses, with a reason, when

- the spot is missing: the peak redness is below ``min_contrast`` (8-bit levels);
- the spot is saturated: more than ``max_saturated`` of its pixels are clipped in red, so the
  centroid is biased by the clipping (lower the exposure);
- the spot is ambiguous: a second blob reaches ``ambiguity_ratio`` of the first.

Coordinates are (x, y) pixels, OpenCV's convention (origin at the centre of the top-left
pixel).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError


class SpotError(InputError):
    """No single usable laser spot in the image (the message says which case)."""


@dataclass(frozen=True)
class Spot:
    """A detected spot: centre (x, y) in pixels, its peak contrast and its area (pixels)."""

    x: float
    y: float
    peak: float
    area_px: int


@dataclass(frozen=True)
class SpotDetector:
    """Settings of :meth:`find` (defaults suit an 8-bit camera and a ~3-15 px spot).

    Attributes
    ----------
    blur_sigma_px : float
        Gaussian smoothing of the contrast map before the peak search.
    max_spot_px : int
        Diameter of the top-hat disk: spots must be smaller, skin features larger.
    min_contrast : float
        Smallest peak contrast (redness above the local skin) accepted, 8-bit levels.
    max_saturated : float
        Largest fraction of spot pixels clipped at 255 in red.
    ambiguity_ratio : float
        A second blob this strong (relative to the first) makes the spot ambiguous.
    """

    blur_sigma_px: float = 1.5
    max_spot_px: int = 21
    min_contrast: float = 20.0
    max_saturated: float = 0.25
    ambiguity_ratio: float = 0.6

    def find(self, image: NDArray[np.uint8]) -> Spot:
        """Locate the spot in an (H, W, 3) uint8 image in **BGR** order (OpenCV's)."""
        if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
            raise SpotError("the laser spot needs a colour (H, W, 3) uint8 BGR image")
        b, g, r = cv2.split(np.ascontiguousarray(image))
        # R - max(G, B) clipped at 0 is an integer 0..255: uint8 (saturating subtraction)
        # holds it exactly, and the top-hat of integers is the same in uint8 as in float32
        # (min/max and one subtraction that cannot go below 0), at a quarter of the cost
        redness = cv2.subtract(r, cv2.max(g, b))
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (self.max_spot_px, self.max_spot_px))
        contrast = cv2.morphologyEx(redness, cv2.MORPH_TOPHAT, disk).astype(np.float32)
        smooth = cv2.GaussianBlur(contrast, (0, 0), self.blur_sigma_px)
        peak = float(smooth.max())
        if peak < self.min_contrast:
            raise SpotError(
                f"no laser spot: the strongest red stands {peak:.0f} levels above the skin "
                f"(need {self.min_contrast:.0f})"
            )
        mask = (smooth >= 0.5 * peak).astype(np.uint8)
        count, labels, stats, _ = cv2.connectedComponentsWithStats(mask, connectivity=8)

        def box(i: int) -> tuple[slice, slice]:  # component i's bounding box
            x, y, w, h = (int(v) for v in stats[i, :4])
            return slice(y, y + h), slice(x, x + w)

        # per component within its box: the same values as over the whole image, a
        # fraction of the work (the centroid's sums are of integers, exact in any order)
        strengths = [float(smooth[box(i)][labels[box(i)] == i].max()) for i in range(1, count)]
        order = np.argsort(strengths)[::-1]
        best = int(order[0]) + 1
        if len(order) > 1 and strengths[order[1]] >= self.ambiguity_ratio * strengths[order[0]]:
            second = int(order[1]) + 1
            raise SpotError(
                "ambiguous laser spot: two red blobs at "
                f"({stats[best, 0]}, {stats[best, 1]}) and ({stats[second, 0]}, "
                f"{stats[second, 1]}) of similar strength"
            )
        rows, cols = box(best)
        blob = labels[rows, cols] == best
        if float(np.mean(image[rows, cols, 2][blob] == 255)) > self.max_saturated:
            raise SpotError("the laser spot is saturated (clipped red): lower the exposure")
        weights = np.where(blob, contrast[rows, cols], 0.0)
        total = float(weights.sum())
        if total <= 0:
            raise SpotError("no laser spot: the red blob has no weight")
        ys, xs = np.indices(blob.shape)
        return Spot(
            x=float((weights * (xs + cols.start)).sum() / total),
            y=float((weights * (ys + rows.start)).sum() / total),
            peak=float(contrast[rows, cols][blob].max()),
            area_px=int(blob.sum()),
        )
