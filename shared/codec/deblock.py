"""The in-loop deblocking filter (H.264's, 8.7), run by encoder and decoder alike.

Every 4x4 block edge gets a strength: 4 on a macroblock edge touching an intra macroblock,
3 on an inner edge of one, 2 where either block has coded levels, 1 where the two blocks
predict from different pictures or vectors 1 sample apart or more, else 0 (and 0 next to
the region of interest, whose samples the lossless layer restores). Where the step across
the edge is small enough to be a coding artefact (H.264's alpha/beta thresholds at the
QP), it is smoothed: strong filtering across intra macroblock edges, clipped (tc0)
corrections elsewhere. Per macroblock in raster order: vertical edges, then horizontal.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec.framecoder import I16, INTRA, ROI

ALPHA = np.array(
    [0] * 16
    + [4, 4, 5, 6, 7, 8, 9, 10, 12, 13, 15, 17, 20, 22, 25, 28, 32, 36, 40, 45, 50, 56, 63, 71]
    + [80, 90, 101, 113, 127, 144, 162, 182, 203, 226, 255, 255],
    np.int64,
)
BETA = np.array(
    [0] * 16
    + [2, 2, 2, 3, 3, 3, 3, 4, 4, 4, 6, 6, 7, 7, 8, 8, 9, 9, 10, 10, 11, 11, 12, 12, 13, 13]
    + [14, 14, 15, 15, 16, 16, 17, 17, 18, 18],
    np.int64,
)
TC0 = np.array(
    [[0, 0, 0]] * 17
    + [[0, 0, 1]] * 4
    + [[0, 1, 1]] * 2
    + [[1, 1, 1]] * 4
    + [[1, 1, 2]] * 4
    + [[1, 2, 3], [1, 2, 3], [2, 2, 3], [2, 2, 4], [2, 3, 4], [2, 3, 4], [3, 3, 5], [3, 4, 6]]
    + [[3, 4, 6], [4, 5, 7], [4, 5, 8], [4, 6, 9], [5, 7, 10], [6, 8, 11], [6, 8, 13]]
    + [[7, 10, 14], [8, 11, 16], [9, 12, 18], [10, 13, 20], [11, 15, 23], [13, 17, 25]],
    np.int64,
)


@numba.njit(cache=True, inline="always")
def _clip(v: int, lo: int, hi: int) -> int:  # pragma: no cover - compiled
    return min(max(v, lo), hi)


@numba.njit(cache=True)
def _strength(  # pragma: no cover - compiled
    mbt: NDArray[np.int32],
    nzl: NDArray[np.uint8],
    mvg: NDArray[np.int32],
    hasg: NDArray[np.uint8],
    ya: int,
    xa: int,
    yb: int,
    xb: int,
    mb_edge: bool,
) -> int:
    """Strength of the edge between 4x4 blocks a (ya, xa) and b (yb, xb)."""
    ta, tb = mbt[ya // 4, xa // 4], mbt[yb // 4, xb // 4]
    if ta == ROI or tb == ROI:
        return 0
    if ta == INTRA or tb == INTRA or ta == I16 or tb == I16:
        return 4 if mb_edge else 3
    if nzl[ya, xa] or nzl[yb, xb]:
        return 2
    ga, gb = (ya // 2, xa // 2), (yb // 2, xb // 2)
    if ga == gb:
        return 0
    for lst in range(2):
        ha, hb = hasg[lst, ga[0], ga[1]], hasg[lst, gb[0], gb[1]]
        if ha != hb:
            return 1
        if ha:
            if abs(mvg[lst, ga[0], ga[1], 0] - mvg[lst, gb[0], gb[1], 0]) >= 4:
                return 1
            if abs(mvg[lst, ga[0], ga[1], 1] - mvg[lst, gb[0], gb[1], 1]) >= 4:
                return 1
    return 0


@numba.njit(cache=True)
def _filter_line(  # pragma: no cover - compiled
    p: NDArray[np.uint8], y: int, x: int, dy: int, dx: int, bs: int, qp: int, chroma: bool
) -> None:
    """Filter across the edge before sample (y, x); (dy, dx) steps across it."""
    alpha, beta = ALPHA[qp], BETA[qp]
    p0 = np.int32(p[y - dy, x - dx])
    q0 = np.int32(p[y, x])
    p1 = np.int32(p[y - 2 * dy, x - 2 * dx])
    q1 = np.int32(p[y + dy, x + dx])
    if not (abs(p0 - q0) < alpha and abs(p1 - p0) < beta and abs(q1 - q0) < beta):
        return
    if chroma:
        if bs == 4:
            p[y - dy, x - dx] = (2 * p1 + p0 + q1 + 2) >> 2
            p[y, x] = (2 * q1 + q0 + p1 + 2) >> 2
        else:
            tc = TC0[qp, bs - 1] + 1
            d = _clip((((q0 - p0) << 2) + (p1 - q1) + 4) >> 3, -tc, tc)
            p[y - dy, x - dx] = _clip(p0 + d, 0, 255)
            p[y, x] = _clip(q0 - d, 0, 255)
        return
    p2 = np.int32(p[y - 3 * dy, x - 3 * dx])
    q2 = np.int32(p[y + 2 * dy, x + 2 * dx])
    ap, aq = abs(p2 - p0), abs(q2 - q0)
    if bs == 4:
        p3 = np.int32(p[y - 4 * dy, x - 4 * dx])
        q3 = np.int32(p[y + 3 * dy, x + 3 * dx])
        small = abs(p0 - q0) < (alpha >> 2) + 2
        if ap < beta and small:
            p[y - dy, x - dx] = (p2 + 2 * p1 + 2 * p0 + 2 * q0 + q1 + 4) >> 3
            p[y - 2 * dy, x - 2 * dx] = (p2 + p1 + p0 + q0 + 2) >> 2
            p[y - 3 * dy, x - 3 * dx] = (2 * p3 + 3 * p2 + p1 + p0 + q0 + 4) >> 3
        else:
            p[y - dy, x - dx] = (2 * p1 + p0 + q1 + 2) >> 2
        if aq < beta and small:
            p[y, x] = (p1 + 2 * p0 + 2 * q0 + 2 * q1 + q2 + 4) >> 3
            p[y + dy, x + dx] = (p0 + q0 + q1 + q2 + 2) >> 2
            p[y + 2 * dy, x + 2 * dx] = (2 * q3 + 3 * q2 + q1 + q0 + p0 + 4) >> 3
        else:
            p[y, x] = (2 * q1 + q0 + p1 + 2) >> 2
        return
    tc0 = TC0[qp, bs - 1]
    tc = tc0 + (1 if ap < beta else 0) + (1 if aq < beta else 0)
    d = _clip((((q0 - p0) << 2) + (p1 - q1) + 4) >> 3, -tc, tc)
    p[y - dy, x - dx] = _clip(p0 + d, 0, 255)
    p[y, x] = _clip(q0 - d, 0, 255)
    if ap < beta:
        p[y - 2 * dy, x - 2 * dx] = p1 + _clip(
            (p2 + ((p0 + q0 + 1) >> 1) - (p1 << 1)) >> 1, -tc0, tc0
        )
    if aq < beta:
        p[y + dy, x + dx] = q1 + _clip((q2 + ((p0 + q0 + 1) >> 1) - (q1 << 1)) >> 1, -tc0, tc0)


@numba.njit(cache=True)
def deblock(  # pragma: no cover - compiled
    rec_y: NDArray[np.uint8],
    rec_u: NDArray[np.uint8],
    rec_v: NDArray[np.uint8],
    mbt: NDArray[np.int32],
    nzl: NDArray[np.uint8],
    mvg: NDArray[np.int32],
    hasg: NDArray[np.uint8],
    qp: int,
    qpc: int,
) -> None:
    """Filter a reconstructed picture in place (its macroblock grids as coded)."""
    mbh, mbw = mbt.shape
    for mby in range(mbh):
        for mbx in range(mbw):
            for direction in range(2):  # 0: vertical edges, 1: horizontal
                for e in range(4):
                    if direction == 0 and e == 0 and mbx == 0:
                        continue
                    if direction == 1 and e == 0 and mby == 0:
                        continue
                    for k in range(4):
                        if direction == 0:
                            yb, xb = 4 * mby + k, 4 * mbx + e
                            ya, xa = yb, xb - 1
                        else:
                            yb, xb = 4 * mby + e, 4 * mbx + k
                            ya, xa = yb - 1, xb
                        bs = _strength(mbt, nzl, mvg, hasg, ya, xa, yb, xb, e == 0)
                        if bs == 0:
                            continue
                        for i in range(4):
                            if direction == 0:
                                _filter_line(rec_y, 4 * yb + i, 4 * xb, 0, 1, bs, qp, False)
                            else:
                                _filter_line(rec_y, 4 * yb, 4 * xb + i, 1, 0, bs, qp, False)
                        if e % 2 == 0:  # chroma edges at 0 and 4 of the 8x8 block
                            for c in range(2):
                                pc = rec_u if c == 0 else rec_v
                                for i in range(2):
                                    if direction == 0:
                                        _filter_line(pc, 2 * yb + i, 2 * xb, 0, 1, bs, qpc, True)
                                    else:
                                        _filter_line(pc, 2 * yb, 2 * xb + i, 1, 0, bs, qpc, True)
