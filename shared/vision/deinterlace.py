"""De-interlacing by field interpolation (seed section 3.1, eqs. 6-7).

Rows are counted from 0; the top field is the even rows (0, 2, 4, ...), the bottom field the
odd rows. "Bob" de-interlacing turns each interlaced frame into two progressive frames at
twice the rate: each field keeps its own rows and the missing rows are interpolated from
that field alone (intra-field). Borders: field rows are mirrored without repeating the edge
row (numpy ``reflect``, OpenCV ``BORDER_REFLECT_101``).

Methods (all 8-bit in, 8-bit out):

``seed-sinc8``
    eq. (6) in floating point: the 8-tap truncated sinc normalised to sum 1,
    ``(105/152) * [-1/7, 1/5, -1/3, 1, 1, -1/3, 1/5, -1/7]``, rounded to nearest.
``seed-int``
    eq. (7) with the rounding fixed (SEED-NOTES): ``floor((-10 a + 14 b - 23 c + 69 d + 69 e
    - 23 f + 14 g - 10 h + 50) / 100)`` clipped to 0..255 (the seed's ``+30`` biased every
    interpolated pixel down by 0.2 levels).
``linear``, ``line-double``
    Baselines: the mean of the two neighbouring field rows; repeating the row above.

Frames are (H, W) or (H, W, C) uint8 arrays; the filter runs down axis 0, so colour channels
and 4:2:0 chroma planes (passed separately) are handled alike.
"""

from __future__ import annotations

from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError

FieldOrder = Literal["tff", "bff"]
Frame = NDArray[np.uint8]

#: eq. (6): 4 taps above and 4 below the missing row, in field-row order K-3 .. K+4.
SINC8_TAPS = (105.0 / 152.0) * np.array(
    [-1 / 7, 1 / 5, -1 / 3, 1.0, 1.0, -1 / 3, 1 / 5, -1 / 7], dtype=np.float64
)
#: eq. (7): the integer taps (they sum to 100) and the corrected rounding offset.
INT_TAPS = np.array([-10, 14, -23, 69, 69, -23, 14, -10], dtype=np.int32)
INT_ROUNDING = 50
METHODS = ("seed-sinc8", "seed-int", "linear", "line-double")


class DeinterlaceError(InputError):
    """A frame or an option the de-interlacer cannot take."""


def split_fields(frame: Frame) -> tuple[Frame, Frame]:
    """(top, bottom): the even rows and the odd rows."""
    return frame[0::2], frame[1::2]


def weave(top: Frame, bottom: Frame) -> Frame:
    """Interleave two fields back into one frame (top rows first)."""
    if top.shape[1:] != bottom.shape[1:] or not 0 <= top.shape[0] - bottom.shape[0] <= 1:
        raise DeinterlaceError("fields do not belong to one frame (shapes differ)")
    out = np.empty((top.shape[0] + bottom.shape[0], *top.shape[1:]), dtype=top.dtype)
    out[0::2], out[1::2] = top, bottom
    return out


def _check(frame: Frame) -> None:
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        raise DeinterlaceError("frames must be uint8 arrays")
    if frame.ndim not in (2, 3) or frame.shape[0] < 2 or frame.shape[1] < 1:
        raise DeinterlaceError(f"frame shape {frame.shape} is not (H>=2, W) or (H, W, C)")


def _missing_rows(field: Frame, first_offset: int, count: int, method: str) -> Frame:
    """Interpolate ``count`` rows, the j-th lying between field rows ``j + first_offset`` and
    ``j + first_offset + 1`` (field coordinates; out-of-range rows mirrored)."""
    n = field.shape[0]
    # Field rows needed: from first_offset - 3 to first_offset + count + 3 (taps K-3..K+4).
    lo, hi = first_offset - 3, first_offset + count + 4
    index = np.arange(lo, hi)
    if n == 1:
        index = np.zeros_like(index)
    else:
        period = 2 * (n - 1)
        index = np.abs(index) % period
        index = np.where(index >= n, period - index, index)
    rows = field[index]  # padded field; row r here is field row lo + r
    if method == "line-double":
        return np.array(rows[3 : 3 + count], dtype=np.uint8)
    if method == "linear":
        a = rows[3 : 3 + count].astype(np.uint16)
        b = rows[4 : 4 + count].astype(np.uint16)
        return ((a + b + 1) >> 1).astype(np.uint8)
    if method == "seed-sinc8":
        acc = _vertical_taps(rows, SINC8_TAPS, cv2.CV_64F, count)
        return np.asarray(np.clip(np.rint(acc), 0, 255), dtype=np.uint8)
    if method == "seed-int":
        # Integer taps on 8-bit data: every partial sum is an integer below 2^24, so float32
        # holds it exactly and the result is bit-exact integer arithmetic.
        iacc = _vertical_taps(rows, INT_TAPS.astype(np.float32), cv2.CV_32F, count)
        return np.asarray(np.clip(np.floor_divide(iacc + INT_ROUNDING, 100), 0, 255), np.uint8)
    raise DeinterlaceError(f"unknown method {method!r}; use one of {', '.join(METHODS)}")


def _vertical_taps(rows: Frame, taps: NDArray[Any], depth: int, count: int) -> NDArray[Any]:
    """``out[r] = sum_j taps[j] * rows[r + j]`` for r < count, by OpenCV's ``filter2D`` in
    ``depth`` (CV_32F or CV_64F); ``rows`` is the padded field, (n, W) or (n, W, C)."""
    kernel: NDArray[Any] = np.asarray(taps, dtype=np.float64).reshape(-1, 1)
    if depth == cv2.CV_32F:
        kernel = kernel.astype(np.float32)
    planes = rows if rows.ndim == 2 else rows.reshape(rows.shape[0], -1)
    out = cv2.filter2D(planes, depth, kernel, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT)
    return np.asarray(out[:count].reshape((count, *rows.shape[1:])))


def interpolate_field(frame: Frame, parity: int, method: str = "seed-int") -> Frame:
    """The progressive frame made from one field of ``frame``.

    Parameters
    ----------
    frame : (H, W) or (H, W, C) ndarray of uint8
        The interlaced frame.
    parity : {0, 1}
        0 keeps the top field (even rows), 1 the bottom field (odd rows).
    method : str
        One of :data:`METHODS`.
    """
    _check(frame)
    if parity not in (0, 1):
        raise DeinterlaceError("parity must be 0 (top field) or 1 (bottom field)")
    h = frame.shape[0]
    field = frame[parity::2]
    out = np.empty_like(frame)
    out[parity::2] = field
    missing = len(range(1 - parity, h, 2))
    # Top field: missing row 2m+1 lies between field rows m and m+1 (offset 0).
    # Bottom field: missing row 2m lies between field rows m-1 and m (offset -1).
    out[1 - parity :: 2] = _missing_rows(field, -parity, missing, method)
    return out


def bob(frame: Frame, method: str = "seed-int", order: FieldOrder = "tff") -> tuple[Frame, Frame]:
    """The two progressive frames of one interlaced frame, in display order."""
    if order not in ("tff", "bff"):
        raise DeinterlaceError("field order must be 'tff' or 'bff'")
    first, second = (0, 1) if order == "tff" else (1, 0)
    return interpolate_field(frame, first, method), interpolate_field(frame, second, method)
