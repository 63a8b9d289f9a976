"""Region-of-interest masks: drawing them (rectangle, polygon) and coding them losslessly.

A mask travels as a bitmap (never as a polygon to re-rasterise), so the decoder's ROI is the
encoder's bit for bit whatever library draws polygons. The bitmap is coded JBIG-style: each
bit under the context of 10 causal neighbours, adaptive binary range coding.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec.rangecoder import decode_bit, encode_bit

# Causal neighbours (dy, dx) of the 10-pixel template (JBIG's three-line template).
_TEMPLATE = np.array(
    [(0, -1), (0, -2), (0, -3), (0, -4), (-1, -2), (-1, -1), (-1, 0), (-1, 1), (-1, 2), (-2, 0)],
    np.int64,
)
MASK_CONTEXTS = 1 << len(_TEMPLATE)


def rectangle_mask(shape: tuple[int, int], x: int, y: int, w: int, h: int) -> NDArray[np.bool_]:
    """A (H, W) mask true inside the rectangle (clipped to the image)."""
    mask = np.zeros(shape, np.bool_)
    mask[max(y, 0) : max(y + h, 0), max(x, 0) : max(x + w, 0)] = True
    return mask


def polygon_mask(
    shape: tuple[int, int], points: Sequence[tuple[float, float]]
) -> NDArray[np.bool_]:
    """A (H, W) mask true inside the polygon (x, y vertices in pixels, as drawn by mouse)."""
    canvas = np.zeros(shape, np.uint8)
    pts = np.round(np.asarray(points, np.float64)).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(canvas, [pts], 1)
    return canvas.astype(np.bool_)


@numba.njit(cache=True, nogil=True)  # threads code planes side by side
def code_mask(  # pragma: no cover - compiled
    mask: NDArray[np.uint8],
    decode: bool,
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    template: NDArray[np.int64],
) -> None:
    """Encode ``mask`` (0/1) into ``buf`` or decode it from ``buf`` into ``mask``."""
    h, w = mask.shape
    for y in range(h):
        for x in range(w):
            ctx = 0
            for k in range(template.shape[0]):
                yy = y + template[k, 0]
                xx = x + template[k, 1]
                bit = 0
                if 0 <= yy and 0 <= xx < w:
                    bit = mask[yy, xx]
                ctx = (ctx << 1) | bit
            if decode:
                mask[y, x] = decode_bit(st, buf, model, ctx)
            else:
                encode_bit(st, buf, model, ctx, int(mask[y, x]))


def template() -> NDArray[np.int64]:
    """The context template, for :func:`code_mask`."""
    return _TEMPLATE
