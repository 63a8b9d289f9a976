"""Intra prediction: H.264's nine 4x4 luma modes (8.3.1.2) and three 8x8 chroma modes.

A 4x4 block is predicted from the 13 reconstructed samples around it, gathered into one
(13,) array ``nb``: ``nb[0]`` the corner M, ``nb[1:9]`` the row above A..H (E..H, above
right, replaced by D where not yet decoded, as the standard does), ``nb[9:13]`` the column
on the left I..L. Modes needing samples that do not exist are not allowed (:func:`allowed`).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

N_MODES = 9
V, H, DC, DDL, DDR, VR, HD, VL, HU = range(9)
CHROMA_DC, CHROMA_H, CHROMA_V = 0, 1, 2


@numba.njit(cache=True, inline="always")
def gather(  # pragma: no cover - compiled
    rec: NDArray[np.uint8],
    y: int,
    x: int,
    top: bool,
    left: bool,
    topright: bool,
    nb: NDArray[np.int32],
) -> None:
    """The neighbours of the 4x4 block at (y, x) of ``rec`` into ``nb`` (see module)."""
    for i in range(13):
        nb[i] = 128
    if top:
        for i in range(4):
            nb[1 + i] = rec[y - 1, x + i]
        for i in range(4):
            nb[5 + i] = rec[y - 1, x + 4 + i] if topright else nb[4]
    if left:
        for j in range(4):
            nb[9 + j] = rec[y + j, x - 1]
    if top and left:
        nb[0] = rec[y - 1, x - 1]


@numba.njit(cache=True, inline="always")
def allowed(mode: int, top: bool, left: bool) -> bool:  # pragma: no cover - compiled
    """Whether ``mode`` has the neighbours it needs."""
    if mode == DC:
        return True
    if mode == V or mode == DDL or mode == VL:
        return top
    if mode == H or mode == HU:
        return left
    return top and left


@numba.njit(cache=True, inline="always")
def _t(nb: NDArray[np.int32], i: int) -> int:  # pragma: no cover - compiled
    return nb[1 + i]  # p[i, -1], i = -1 .. 7 (i = -1 is M)


@numba.njit(cache=True, inline="always")
def _l(nb: NDArray[np.int32], j: int) -> int:  # pragma: no cover - compiled
    return nb[0] if j < 0 else nb[9 + j]  # p[-1, j], j = -1 .. 3


@numba.njit(cache=True)
def predict4(  # pragma: no cover - compiled
    nb: NDArray[np.int32], mode: int, top: bool, left: bool, out: NDArray[np.int32]
) -> None:
    """The (16,) raster prediction of ``mode`` from neighbours ``nb``."""
    for y in range(4):
        for x in range(4):
            if mode == V:
                p = _t(nb, x)
            elif mode == H:
                p = _l(nb, y)
            elif mode == DC:
                if top and left:
                    p = (nb[1] + nb[2] + nb[3] + nb[4] + nb[9] + nb[10] + nb[11] + nb[12] + 4) >> 3
                elif left:
                    p = (nb[9] + nb[10] + nb[11] + nb[12] + 2) >> 2
                elif top:
                    p = (nb[1] + nb[2] + nb[3] + nb[4] + 2) >> 2
                else:
                    p = 128
            elif mode == DDL:
                if x == 3 and y == 3:
                    p = (_t(nb, 6) + 3 * _t(nb, 7) + 2) >> 2
                else:
                    p = (_t(nb, x + y) + 2 * _t(nb, x + y + 1) + _t(nb, x + y + 2) + 2) >> 2
            elif mode == DDR:
                if x > y:
                    p = (_t(nb, x - y - 2) + 2 * _t(nb, x - y - 1) + _t(nb, x - y) + 2) >> 2
                elif x < y:
                    p = (_l(nb, y - x - 2) + 2 * _l(nb, y - x - 1) + _l(nb, y - x) + 2) >> 2
                else:
                    p = (_t(nb, 0) + 2 * nb[0] + _l(nb, 0) + 2) >> 2
            elif mode == VR:
                z = 2 * x - y
                k = x - (y >> 1)
                if z >= 0 and z % 2 == 0:
                    p = (_t(nb, k - 1) + _t(nb, k) + 1) >> 1
                elif z > 0:
                    p = (_t(nb, k - 2) + 2 * _t(nb, k - 1) + _t(nb, k) + 2) >> 2
                elif z == -1:
                    p = (_l(nb, 0) + 2 * nb[0] + _t(nb, 0) + 2) >> 2
                else:
                    p = (_l(nb, y - 1) + 2 * _l(nb, y - 2) + _l(nb, y - 3) + 2) >> 2
            elif mode == HD:
                z = 2 * y - x
                k = y - (x >> 1)
                if z >= 0 and z % 2 == 0:
                    p = (_l(nb, k - 1) + _l(nb, k) + 1) >> 1
                elif z > 0:
                    p = (_l(nb, k - 2) + 2 * _l(nb, k - 1) + _l(nb, k) + 2) >> 2
                elif z == -1:
                    p = (_l(nb, 0) + 2 * nb[0] + _t(nb, 0) + 2) >> 2
                else:
                    p = (_t(nb, x - 1) + 2 * _t(nb, x - 2) + _t(nb, x - 3) + 2) >> 2
            elif mode == VL:
                k = x + (y >> 1)
                if y % 2 == 0:
                    p = (_t(nb, k) + _t(nb, k + 1) + 1) >> 1
                else:
                    p = (_t(nb, k) + 2 * _t(nb, k + 1) + _t(nb, k + 2) + 2) >> 2
            else:  # HU
                z = x + 2 * y
                k = y + (x >> 1)
                if z < 5 and z % 2 == 0:
                    p = (_l(nb, k) + _l(nb, k + 1) + 1) >> 1
                elif z < 5:
                    p = (_l(nb, k) + 2 * _l(nb, k + 1) + _l(nb, k + 2) + 2) >> 2
                elif z == 5:
                    p = (_l(nb, 2) + 3 * _l(nb, 3) + 2) >> 2
                else:
                    p = _l(nb, 3)
            out[4 * y + x] = p


@numba.njit(cache=True)
def predict_chroma(  # pragma: no cover - compiled
    rec: NDArray[np.uint8], y: int, x: int, mode: int, top: bool, left: bool, out: NDArray[np.int32]
) -> None:
    """The (8, 8) prediction of the chroma block at (y, x): DC, horizontal or vertical."""
    if mode == CHROMA_H and left:
        for j in range(8):
            for i in range(8):
                out[j, i] = rec[y + j, x - 1]
    elif mode == CHROMA_V and top:
        for j in range(8):
            for i in range(8):
                out[j, i] = rec[y - 1, x + i]
    else:
        s, n = 0, 0
        if top:
            for i in range(8):
                s += rec[y - 1, x + i]
            n += 8
        if left:
            for j in range(8):
                s += rec[y + j, x - 1]
            n += 8
        p = (s + n // 2) // n if n else 128
        for j in range(8):
            for i in range(8):
                out[j, i] = p


V16, H16, DC16, PLANE16 = range(4)


@numba.njit(cache=True, inline="always")
def allowed16(mode: int, top: bool, left: bool) -> bool:  # pragma: no cover - compiled
    """Whether the 16x16 ``mode`` has its neighbours."""
    if mode == V16:
        return top
    if mode == H16:
        return left
    if mode == PLANE16:
        return top and left
    return True


@numba.njit(cache=True)
def predict16(  # pragma: no cover - compiled
    rec: NDArray[np.uint8], y: int, x: int, mode: int, top: bool, left: bool, out: NDArray[np.int32]
) -> None:
    """H.264's 16x16 luma prediction (8.3.3): vertical, horizontal, DC or plane, (16, 16)."""
    if mode == V16 and top:
        for j in range(16):
            for i in range(16):
                out[j, i] = rec[y - 1, x + i]
    elif mode == H16 and left:
        for j in range(16):
            for i in range(16):
                out[j, i] = rec[y + j, x - 1]
    elif mode == PLANE16 and top and left:
        hh, vv = 0, 0
        for k in range(8):
            hh += (k + 1) * (np.int32(rec[y - 1, x + 8 + k]) - np.int32(rec[y - 1, x + 6 - k]))
            vv += (k + 1) * (np.int32(rec[y + 8 + k, x - 1]) - np.int32(rec[y + 6 - k, x - 1]))
        a = 16 * (np.int32(rec[y + 15, x - 1]) + np.int32(rec[y - 1, x + 15]))
        b = (5 * hh + 32) >> 6
        c = (5 * vv + 32) >> 6
        for j in range(16):
            for i in range(16):
                out[j, i] = min(max((a + b * (i - 7) + c * (j - 7) + 16) >> 5, 0), 255)
    else:
        s, n = 0, 0
        if top:
            for i in range(16):
                s += rec[y - 1, x + i]
            n += 16
        if left:
            for j in range(16):
                s += rec[y + j, x - 1]
            n += 16
        p = (s + n // 2) // n if n else 128
        for j in range(16):
            for i in range(16):
                out[j, i] = p
