"""The previous visit's frame brought onto the current one, aligned on the wound.

The robot films the wound from a fixed distance (the laser measures it), so between two
visits the picture differs by where the wound sits in the frame and, a little, by the
distance. :func:`align` maps the previous frame onto the current one:

1. **ROI centroids**: the previous ROI mask's centroid goes to the current one's; the
   previous frame is scaled about it by ``d_previous / d_current`` (the visits' laser
   distances: apparent size goes as 1 / distance), never by the ROI areas, which would hide
   the very growth or shrinkage the physician looks for;
2. **skin refinement**: the translation is refined by OpenCV's ECC (enhanced correlation
   coefficient, translation only) on the grey pictures in a band around the current ROI,
   the skin whose texture does not change with the wound; a refinement that does not
   converge or moves further than :data:`MAX_REFINE_PX` is not taken.

Conventions: images are (H, W) or (H, W, 3) uint8 arrays, masks (H, W) bool or uint8 (> 127
inside); pixel coordinates are (x, y) with x to the right, y down, origin at the top-left
pixel's centre. :class:`Alignment` maps previous-frame pixels to current-frame pixels:
``p_current = scale * (p_previous - c_previous) + c_current + shift``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError

#: Largest correction ECC may add to the centroid alignment, pixels.
MAX_REFINE_PX = 40.0
#: Width of the skin band around the current ROI used for the refinement, pixels.
BAND_PX = 48
#: Scale factors outside this range are refused (a distance ratio gone wrong).
SCALE_RANGE = (0.5, 2.0)

U8 = NDArray[np.uint8]


@dataclass(frozen=True)
class Alignment:
    """A similarity (scale, no rotation) from previous-frame to current-frame pixels.

    Attributes
    ----------
    scale : float
        Previous-to-current size ratio.
    previous_centre, current_centre : tuple of float
        The ROI centroids (x, y), pixels.
    shift : tuple of float
        The refinement's (x, y) correction, pixels.
    method : str
        ``"roi-centroid"``, ``"roi-centroid+ecc"`` or ``"identity"`` (no ROI to align on).
    """

    scale: float
    previous_centre: tuple[float, float]
    current_centre: tuple[float, float]
    shift: tuple[float, float] = (0.0, 0.0)
    method: str = "roi-centroid"

    def inverse_matrix(self) -> NDArray[np.float64]:
        """The (2, 3) affine matrix taking current-frame pixels to previous-frame pixels
        (for ``cv2.warpAffine(..., flags=cv2.WARP_INVERSE_MAP)``)."""
        s = self.scale
        (px, py), (cx, cy), (sx, sy) = self.previous_centre, self.current_centre, self.shift
        return np.array(
            [[1 / s, 0.0, px - (cx + sx) / s], [0.0, 1 / s, py - (cy + sy) / s]], np.float64
        )

    @property
    def translation(self) -> tuple[float, float]:
        """Where the previous centroid lands minus where it was, (x, y) pixels."""
        (px, py), (cx, cy), (sx, sy) = self.previous_centre, self.current_centre, self.shift
        return cx + sx - px, cy + sy - py

    def to_json(self) -> dict[str, object]:
        """The alignment as JSON (the viewer's ``X-Registration`` header)."""
        dx, dy = self.translation
        return {"scale": self.scale, "dx": dx, "dy": dy, "shift": list(self.shift),
                "previous_centre": list(self.previous_centre),
                "current_centre": list(self.current_centre), "method": self.method}  # fmt: skip


def _bool_mask(mask: NDArray[np.generic]) -> NDArray[np.bool_]:
    m = np.asarray(mask)
    if m.ndim != 2:
        raise InputError(f"an ROI mask must be (H, W), not {m.shape}")
    return m > 127 if m.dtype == np.uint8 else m.astype(bool)


def centroid(mask: NDArray[np.generic]) -> tuple[float, float] | None:
    """The (x, y) centroid of a mask's inside, pixels; ``None`` for an empty mask."""
    m = _bool_mask(mask)
    ys, xs = np.nonzero(m)
    if xs.size == 0:
        return None
    return float(xs.mean()), float(ys.mean())


def _grey(image: U8) -> NDArray[np.float32]:
    img: NDArray[np.uint8] = np.asarray(image)
    if img.ndim == 3:
        img = np.asarray(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), np.uint8)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise InputError(f"a frame must be (H, W) or (H, W, 3) uint8, not {img.shape}")
    return img.astype(np.float32)


def warp(previous: U8, alignment: Alignment, size: tuple[int, int]) -> U8:
    """The previous frame resampled on the current frame's pixels.

    Parameters
    ----------
    previous : (H, W) or (H, W, 3) ndarray of uint8
        The previous visit's frame.
    alignment : Alignment
        Previous-to-current mapping.
    size : tuple of int
        The current frame's (width, height).

    Returns
    -------
    ndarray of uint8
        (height, width[, 3]); pixels the previous frame does not cover are 0.
    """
    out = cv2.warpAffine(
        np.ascontiguousarray(previous), alignment.inverse_matrix(), size,
        flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_CONSTANT,
    )  # fmt: skip
    return np.asarray(out, np.uint8)


def _refine(
    previous: U8, current: U8, current_mask: NDArray[np.bool_], first: Alignment
) -> Alignment:
    """ECC translation on the skin band around the current ROI, from ``first``."""
    h, w = current.shape[:2]
    moved = _grey(warp(previous, first, (w, h)))
    target = _grey(current)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * BAND_PX + 1, 2 * BAND_PX + 1))
    near = np.asarray(cv2.dilate(current_mask.astype(np.uint8), kernel), np.uint8)
    band = (near * (moved > 0)).astype(np.uint8)  # where the warped previous frame has pixels
    if int(band.sum()) < 400:
        return first
    start = np.eye(2, 3, dtype=np.float32)
    criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 60, 1e-4)
    try:
        _, found = cv2.findTransformECC(
            target, moved, start, cv2.MOTION_TRANSLATION, criteria, band, 5
        )
    except cv2.error:
        return first
    matrix = np.asarray(found, np.float64)
    # ECC: moved(x + t) ~ target(x), so the previous content moves by -t
    tx, ty = -float(matrix[0, 2]), -float(matrix[1, 2])
    if not (np.isfinite(tx) and np.isfinite(ty)) or np.hypot(tx, ty) > MAX_REFINE_PX:
        return first
    return Alignment(first.scale, first.previous_centre, first.current_centre,
                     (first.shift[0] + tx, first.shift[1] + ty), "roi-centroid+ecc")  # fmt: skip


def align(
    previous: U8,
    previous_mask: NDArray[np.generic],
    current: U8,
    current_mask: NDArray[np.generic],
    scale: float = 1.0,
    refine: bool = True,
) -> Alignment:
    """How the previous frame maps onto the current one (see the module docstring).

    Parameters
    ----------
    previous, current : ndarray of uint8
        The frames, (H, W) or (H, W, 3) (RGB), each of its own size.
    previous_mask, current_mask : (H, W) ndarray
        Their ROI masks (bool, or uint8 with 255 inside), each of its frame's size.
    scale : float, optional
        Previous-to-current size ratio, ``d_previous / d_current`` (laser distances).
    refine : bool, optional
        Refine the translation on the skin around the ROI (ECC).

    Returns
    -------
    Alignment
        ``method="identity"`` (scale 1, no shift) when either mask is empty.

    Raises
    ------
    InputError
        Masks of the wrong shape, or a scale outside :data:`SCALE_RANGE`.
    """
    if not (np.isfinite(scale) and SCALE_RANGE[0] <= scale <= SCALE_RANGE[1]):
        raise InputError(f"a scale of {scale} between two visits is not plausible")
    pm, cm = _bool_mask(previous_mask), _bool_mask(current_mask)
    if pm.shape != previous.shape[:2] or cm.shape != current.shape[:2]:
        raise InputError("each ROI mask must have its frame's size")
    pc, cc = centroid(pm), centroid(cm)
    if pc is None or cc is None:
        h, w = current.shape[:2]
        mid = ((w - 1) / 2.0, (h - 1) / 2.0)
        ph, pw = previous.shape[:2]
        return Alignment(1.0, ((pw - 1) / 2.0, (ph - 1) / 2.0), mid, method="identity")
    first = Alignment(float(scale), pc, cc)
    return _refine(previous, current, cm, first) if refine else first
