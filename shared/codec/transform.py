"""H.264's 4x4 integer core transform and its QP-scaled quantiser (ITU-T H.264 8.5.12).

The forward transform ``W = Cf X Cf^T`` is exact in integers; the scaling of the
orthogonal transform is folded into the quantiser (multiplication factors ``MF``) and the
dequantiser (``V``), indexed by ``QP % 6`` and the coefficient's position class, with one
doubling of the step per 6 QP. The inverse is H.264's (with its ``>> 1`` on the odd basis
functions and the final ``(x + 32) >> 6``), so a decoder written to the standard
reconstructs what ours does.

All kernels work on (16,) int32 arrays in raster order (``blk[4 * row + col]``) and write
into caller-provided scratch arrays: no allocation per block.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

#: Position class of each raster position: 0 for (even, even), 1 for (odd, odd), 2 otherwise.
_CLASS = np.array([0, 2, 0, 2, 2, 1, 2, 1, 0, 2, 0, 2, 2, 1, 2, 1], np.int64)
_MF6 = np.array(
    [
        [13107, 5243, 8066],
        [11916, 4660, 7490],
        [10082, 4194, 6554],
        [9362, 3647, 5825],
        [8192, 3355, 5243],
        [7282, 2893, 4559],
    ],
    np.int64,
)
_V6 = np.array(
    [[10, 16, 13], [11, 18, 14], [13, 20, 16], [14, 23, 18], [16, 25, 20], [18, 29, 23]], np.int64
)
#: ``MF[qp % 6, pos]`` and ``V[qp % 6, pos]`` per raster position.
MF = _MF6[:, _CLASS].astype(np.int64)
V = _V6[:, _CLASS].astype(np.int64)
#: H.264's zig-zag scan of a 4x4 frame block: scan index -> raster position.
ZIGZAG = np.array([0, 1, 4, 8, 5, 2, 3, 6, 9, 12, 13, 10, 7, 11, 14, 15], np.int64)
#: H.264's chroma QP for a luma QP >= 30 (Table 8-15); below 30 they are equal.
_QPC = np.array(
    [29, 30, 31, 32, 32, 33, 34, 34, 35, 35, 36, 36, 37, 37, 37, 38, 38, 38, 39, 39, 39, 39]
)
QP_MAX = 51


def chroma_qp(qp: int) -> int:
    """The chroma QP H.264 uses beside luma QP ``qp`` (0..51)."""
    return qp if qp < 30 else int(_QPC[qp - 30])


def dc_unit(qp: int) -> int:
    """The DC plane's quantiser step, in units of 4x a 4x4 block's sample sum.

    ``V[qp % 6, 0] << (qp // 6)`` is the dequantised value of one DC level in H.264, and a
    dequantised DC ``d`` shifts every sample of the block by ``d / 64``: a level is a step
    of ``unit / 4`` in the block's sum, the step H.264 itself gives the DC.
    """
    return int(_V6[qp % 6, 0]) << (qp // 6)


@numba.njit(cache=True, inline="always")
def forward(x: NDArray[np.int32], w: NDArray[np.int32]) -> None:  # pragma: no cover
    """``w = Cf x Cf^T`` for a (16,) block ``x`` (raster order)."""
    for r in range(4):
        a, b, c, d = x[4 * r], x[4 * r + 1], x[4 * r + 2], x[4 * r + 3]
        s0, s1, d0, d1 = a + d, b + c, a - d, b - c
        w[4 * r] = s0 + s1
        w[4 * r + 2] = s0 - s1
        w[4 * r + 1] = 2 * d0 + d1
        w[4 * r + 3] = d0 - 2 * d1
    for c in range(4):
        a, b, cc, d = w[c], w[4 + c], w[8 + c], w[12 + c]
        s0, s1, d0, d1 = a + d, b + cc, a - d, b - cc
        w[c] = s0 + s1
        w[8 + c] = s0 - s1
        w[4 + c] = 2 * d0 + d1
        w[12 + c] = d0 - 2 * d1


@numba.njit(cache=True, inline="always")
def inverse(d: NDArray[np.int32], r: NDArray[np.int32]) -> None:  # pragma: no cover
    """H.264's inverse core transform of dequantised ``d`` into residual ``r`` (rounded)."""
    for i in range(4):
        a, b, c, e = d[4 * i], d[4 * i + 1], d[4 * i + 2], d[4 * i + 3]
        e0, e1 = a + c, a - c
        e2, e3 = (b >> 1) - e, b + (e >> 1)
        r[4 * i] = e0 + e3
        r[4 * i + 1] = e1 + e2
        r[4 * i + 2] = e1 - e2
        r[4 * i + 3] = e0 - e3
    for j in range(4):
        a, b, c, e = r[j], r[4 + j], r[8 + j], r[12 + j]
        e0, e1 = a + c, a - c
        e2, e3 = (b >> 1) - e, b + (e >> 1)
        r[j] = (e0 + e3 + 32) >> 6
        r[4 + j] = (e1 + e2 + 32) >> 6
        r[8 + j] = (e1 - e2 + 32) >> 6
        r[12 + j] = (e0 - e3 + 32) >> 6


@numba.njit(cache=True, inline="always")
def quantise(  # pragma: no cover - compiled
    w: NDArray[np.int32], qp: int, deadzone: int, start: int, z: NDArray[np.int32]
) -> int:
    """Levels ``z`` of coefficients ``w`` at ``qp``; returns the number of nonzero levels.

    ``deadzone`` is the rounding offset in 1/6ths of a step (H.264's reference encoder uses
    2 for intra, 1 for inter). Positions before ``start`` (the DC with ``start=1``) are
    left at zero.
    """
    qbits = 15 + qp // 6
    f = (deadzone << qbits) // 6
    m = qp % 6
    n = 0
    for i in range(16):
        if i < start:
            z[i] = 0
            continue
        v = w[i]
        a = (abs(v) * MF[m, i] + f) >> qbits
        if a:
            n += 1
            z[i] = a if v > 0 else -a
        else:
            z[i] = 0
    return n


@numba.njit(cache=True, inline="always")
def dequantise(z: NDArray[np.int32], qp: int, d: NDArray[np.int32]) -> None:  # pragma: no cover
    """H.264's dequantisation ``d = z * V << (qp // 6)``."""
    m = qp % 6
    s = qp // 6
    for i in range(16):
        d[i] = (z[i] * V[m, i]) << s
