"""A patient's wristband held up to a camera: its QR code rendered into a picture.

The simulator's stand-in for the nurse showing the wristband at the bedside
(:mod:`shared.protocol.wristband` says what the code holds). The code is OpenCV's
``cv2.QRCodeEncoder`` output (its quiet zone widened to the standard's four modules),
scaled to whole pixels per module and pasted, black on white, into the luma plane with
neutral chroma.
"""

from __future__ import annotations

import cv2
import numpy as np
from numpy.typing import NDArray

U8 = NDArray[np.uint8]


def render_code(text: str, module_px: int = 4) -> U8:
    """The QR code of ``text`` as a 0/255 grey image, ``module_px`` pixels per module.

    Raises
    ------
    ValueError
        Empty text, or a module size below 1.
    """
    if not text:
        raise ValueError("a wristband code needs text")
    if module_px < 1:
        raise ValueError("module_px must be at least 1")
    code = np.asarray(cv2.QRCodeEncoder.create().encode(text), np.uint8)
    # OpenCV leaves a quiet zone of 2 modules; the standard asks for 4 (a white band)
    code = np.asarray(
        cv2.copyMakeBorder(code, 2, 2, 2, 2, cv2.BORDER_CONSTANT, value=255), np.uint8
    )
    return np.asarray(
        cv2.resize(code, None, fx=module_px, fy=module_px, interpolation=cv2.INTER_NEAREST),
        np.uint8,
    )


def show_on_planes(
    planes: tuple[U8, U8, U8], text: str, module_px: int = 4, corner: tuple[int, int] = (16, 16)
) -> tuple[U8, U8, U8]:
    """4:2:0 BT.601 planes with the wristband's code pasted at ``corner`` (x, y of its
    top-left pixel; even), cropped to the picture. New arrays; the input is not changed."""
    y, u, v = (np.array(p, np.uint8, copy=True) for p in planes)
    code = render_code(text, module_px)
    x0, y0 = (int(c) & ~1 for c in corner)
    h = min(code.shape[0], y.shape[0] - y0)
    w = min(code.shape[1], y.shape[1] - x0)
    if h <= 0 or w <= 0:
        return y, u, v
    # full-range 0/255 to BT.601 limited-range luma (16 black, 235 white)
    y[y0 : y0 + h, x0 : x0 + w] = np.where(code[:h, :w] > 127, 235, 16).astype(np.uint8)
    u[y0 // 2 : (y0 + h) // 2, x0 // 2 : (x0 + w) // 2] = 128
    v[y0 // 2 : (y0 + h) // 2, x0 // 2 : (x0 + w) // 2] = 128
    return y, u, v
