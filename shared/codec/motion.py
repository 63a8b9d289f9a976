"""Motion compensation at quarter-sample precision and the encoder's motion search.

References are padded by :data:`PAD` luma samples (edge replication) so a vector may
point outside the picture. Luma half samples use H.264's 6-tap filter (1, -5, 20, 20, -5,
1) / 32, quarter samples the average of the two nearest (8.4.2.2.1); chroma is bilinear at
1/8 sample (8.4.2.2.2). Vectors are in quarter luma samples; each prediction clamps its
vector so the block stays inside the padding (a corrupt vector cannot read out of bounds,
and both sides clamp alike).
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

PAD = 48
PADC = PAD // 2
#: Widest integer search around the best predictor, luma samples.
SEARCH = 24

# For each quarter position (fy * 4 + fx): two (plane, dy, dx) sources averaged (the same
# source twice for full and half positions). Planes: 0 full, 1 half-x, 2 half-y, 3 centre.
_QTAB = np.array(
    [
        [[0, 0, 0], [0, 0, 0]],
        [[0, 0, 0], [1, 0, 0]],
        [[1, 0, 0], [1, 0, 0]],
        [[1, 0, 0], [0, 0, 1]],
        [[0, 0, 0], [2, 0, 0]],
        [[1, 0, 0], [2, 0, 0]],
        [[1, 0, 0], [3, 0, 0]],
        [[1, 0, 0], [2, 0, 1]],
        [[2, 0, 0], [2, 0, 0]],
        [[2, 0, 0], [3, 0, 0]],
        [[3, 0, 0], [3, 0, 0]],
        [[3, 0, 0], [2, 0, 1]],
        [[2, 0, 0], [0, 1, 0]],
        [[1, 1, 0], [2, 0, 0]],
        [[3, 0, 0], [1, 1, 0]],
        [[1, 1, 0], [2, 0, 1]],
    ],
    np.int64,
)


def pad(plane: NDArray[np.uint8], n: int) -> NDArray[np.uint8]:
    """``plane`` with ``n`` samples of edge replication on every side."""
    return np.pad(plane, n, mode="edge")


@numba.njit(cache=True)
def half_planes(f: NDArray[np.uint8]) -> NDArray[np.uint8]:  # pragma: no cover - compiled
    """(4, H, W) full, half-x, half-y and centre planes of the padded luma ``f``.

    ``out[1][y, x]`` lies between ``f[y, x]`` and ``f[y, x + 1]``; ``out[2][y, x]`` between
    ``f[y, x]`` and ``f[y + 1, x]``; ``out[3]`` at the centre of the four (from the
    unrounded horizontal intermediates, as the standard).
    """
    h, w = f.shape
    out = np.empty((4, h, w), np.uint8)
    mid = np.empty((h, w), np.int32)
    for y in range(h):
        for x in range(w):
            out[0, y, x] = f[y, x]
            a = f[y, max(x - 2, 0)]
            b = f[y, max(x - 1, 0)]
            c = f[y, x]
            d = f[y, min(x + 1, w - 1)]
            e = f[y, min(x + 2, w - 1)]
            g = f[y, min(x + 3, w - 1)]
            v = a - 5 * b + 20 * c + 20 * d - 5 * e + g
            mid[y, x] = v
            out[1, y, x] = min(max((v + 16) >> 5, 0), 255)
    for y in range(h):
        y0, y1, y2 = max(y - 2, 0), max(y - 1, 0), y
        y3, y4, y5 = min(y + 1, h - 1), min(y + 2, h - 1), min(y + 3, h - 1)
        for x in range(w):
            v = f[y0, x] - 5 * f[y1, x] + 20 * f[y2, x] + 20 * f[y3, x] - 5 * f[y4, x] + f[y5, x]
            out[2, y, x] = min(max((v + 16) >> 5, 0), 255)
            m = (
                mid[y0, x]
                - 5 * mid[y1, x]
                + 20 * mid[y2, x]
                + 20 * mid[y3, x]
                - 5 * mid[y4, x]
                + mid[y5, x]
            )
            out[3, y, x] = min(max((m + 512) >> 10, 0), 255)
    return out


@numba.njit(cache=True, inline="always")
def clamp_mv(  # pragma: no cover - compiled
    mv: int, pos: int, size: int, extent: int
) -> int:
    """Clamp a quarter-sample vector component so a block of ``size`` at ``pos`` stays
    inside the padded plane (``extent`` unpadded samples)."""
    lo = (-PAD + 2 - pos) * 4
    hi = (extent + PAD - size - 3 - pos) * 4
    return min(max(mv, lo), hi)


@numba.njit(cache=True)
def luma_pred(  # pragma: no cover - compiled
    planes: NDArray[np.uint8],
    y: int,
    x: int,
    mvy: int,
    mvx: int,
    bh: int,
    bw: int,
    out: NDArray[np.int32],
    oy: int,
    ox: int,
) -> None:
    """The (bh, bw) luma prediction of the block at (y, x) into ``out[oy:, ox:]``."""
    hh = planes.shape[1] - 2 * PAD
    ww = planes.shape[2] - 2 * PAD
    mvy = clamp_mv(mvy, y, bh, hh)
    mvx = clamp_mv(mvx, x, bw, ww)
    iy = y + PAD + (mvy >> 2)
    ix = x + PAD + (mvx >> 2)
    q = (mvy & 3) * 4 + (mvx & 3)
    p0, dy0, dx0 = _QTAB[q, 0, 0], _QTAB[q, 0, 1], _QTAB[q, 0, 2]
    p1, dy1, dx1 = _QTAB[q, 1, 0], _QTAB[q, 1, 1], _QTAB[q, 1, 2]
    if p0 == p1 and dy0 == dy1 and dx0 == dx1:
        for j in range(bh):
            for i in range(bw):
                out[oy + j, ox + i] = planes[p0, iy + j + dy0, ix + i + dx0]
    else:
        for j in range(bh):
            for i in range(bw):
                a = planes[p0, iy + j + dy0, ix + i + dx0]
                b = planes[p1, iy + j + dy1, ix + i + dx1]
                out[oy + j, ox + i] = (a + b + 1) >> 1


@numba.njit(cache=True)
def chroma_pred(  # pragma: no cover - compiled
    c: NDArray[np.uint8],
    y: int,
    x: int,
    mvy: int,
    mvx: int,
    bh: int,
    bw: int,
    out: NDArray[np.int32],
    oy: int,
    ox: int,
) -> None:
    """Bilinear 1/8-sample chroma prediction of the (bh, bw) block at chroma (y, x).

    ``mvy, mvx`` are the luma vector in quarter luma samples = 1/8 chroma samples.
    """
    hh = c.shape[0] - 2 * PADC
    ww = c.shape[1] - 2 * PADC
    mvy = clamp_mv(mvy, 2 * y, 2 * bh, 2 * hh)
    mvx = clamp_mv(mvx, 2 * x, 2 * bw, 2 * ww)
    iy = y + PADC + (mvy >> 3)
    ix = x + PADC + (mvx >> 3)
    fy, fx = mvy & 7, mvx & 7
    w00, w01 = (8 - fx) * (8 - fy), fx * (8 - fy)
    w10, w11 = (8 - fx) * fy, fx * fy
    for j in range(bh):
        for i in range(bw):
            a = c[iy + j, ix + i]
            b = c[iy + j, ix + i + 1]
            cc = c[iy + j + 1, ix + i]
            d = c[iy + j + 1, ix + i + 1]
            out[oy + j, ox + i] = (w00 * a + w01 * b + w10 * cc + w11 * d + 32) >> 6


@numba.njit(cache=True, inline="always")
def mv_bits(d: int) -> int:  # pragma: no cover - compiled
    """Approximate bits of one vector difference component (quarter samples)."""
    a = abs(d)
    if a == 0:
        return 1
    n = 0
    while a > 0:
        a >>= 1
        n += 1
    return 2 * n + 1


@numba.njit(cache=True)
def sad_int(  # pragma: no cover - compiled
    cur: NDArray[np.uint8],
    ref: NDArray[np.uint8],
    y: int,
    x: int,
    dy: int,
    dx: int,
    bh: int,
    bw: int,
    limit: int,
) -> int:
    """SAD of the block at (y, x) against the padded reference at integer offset (dy, dx)."""
    s = 0
    ry, rx = y + PAD + dy, x + PAD + dx
    for j in range(bh):
        for i in range(bw):
            s += abs(np.int32(cur[y + j, x + i]) - np.int32(ref[ry + j, rx + i]))
        if s >= limit:
            return s
    return s


@numba.njit(cache=True)
def satd_block(  # pragma: no cover - compiled
    cur: NDArray[np.uint8],
    y: int,
    x: int,
    pred: NDArray[np.int32],
    oy: int,
    ox: int,
    bh: int,
    bw: int,
) -> int:
    """Sum of 4x4 Hadamard-transformed differences / 2 over a (bh, bw) block."""
    total = 0
    d = np.empty(16, np.int32)
    for by in range(0, bh, 4):
        for bx in range(0, bw, 4):
            for j in range(4):
                for i in range(4):
                    d[4 * j + i] = (
                        np.int32(cur[y + by + j, x + bx + i]) - pred[oy + by + j, ox + bx + i]
                    )
            for j in range(4):
                a0 = d[4 * j] + d[4 * j + 1]
                a1 = d[4 * j] - d[4 * j + 1]
                a2 = d[4 * j + 2] + d[4 * j + 3]
                a3 = d[4 * j + 2] - d[4 * j + 3]
                d[4 * j], d[4 * j + 1], d[4 * j + 2], d[4 * j + 3] = (
                    a0 + a2,
                    a1 + a3,
                    a0 - a2,
                    a1 - a3,
                )
            s = 0
            for i in range(4):
                a0 = d[i] + d[4 + i]
                a1 = d[i] - d[4 + i]
                a2 = d[8 + i] + d[12 + i]
                a3 = d[8 + i] - d[12 + i]
                s += abs(a0 + a2) + abs(a1 + a3) + abs(a0 - a2) + abs(a1 - a3)
            total += s
    return total >> 1


@numba.njit(cache=True)
def search(  # pragma: no cover - compiled
    cur: NDArray[np.uint8],
    planes: NDArray[np.uint8],
    y: int,
    x: int,
    bh: int,
    bw: int,
    cands: NDArray[np.int32],
    n_cands: int,
    pmy: int,
    pmx: int,
    lam: int,
    scratch: NDArray[np.int32],
) -> tuple[int, int, int]:
    """Best quarter-sample vector of the (bh, bw) block at (y, x): (mvy, mvx, cost).

    Integer search: the candidate vectors (rounded), then a small-diamond descent (up to
    :data:`SEARCH` steps); half then quarter refinement over the 8 neighbours by SATD.
    Costs add ``lam`` x the vector's approximate bits (``lam`` in 1/16 units) relative to
    the predictor (pmy, pmx).
    """
    hh = planes.shape[1] - 2 * PAD
    ww = planes.shape[2] - 2 * PAD
    full = planes[0]
    lo_y, hi_y = -PAD + 3 - y, hh + PAD - bh - 4 - y
    lo_x, hi_x = -PAD + 3 - x, ww + PAD - bw - 4 - x
    best_y, best_x, best = 0, 0, 1 << 60
    for k in range(n_cands):
        cy = min(max((cands[k, 0] + 2) >> 2, lo_y), hi_y)
        cx = min(max((cands[k, 1] + 2) >> 2, lo_x), hi_x)
        c = sad_int(cur, full, y, x, cy, cx, bh, bw, best) + (
            lam * (mv_bits(4 * cy - pmy) + mv_bits(4 * cx - pmx)) >> 4
        )
        if c < best:
            best, best_y, best_x = c, cy, cx
    sy, sx = best_y, best_x
    for _ in range(SEARCH):
        moved = False
        for d in range(4):
            dy = (-1, 1, 0, 0)[d]
            dx = (0, 0, -1, 1)[d]
            cy, cx = best_y + dy, best_x + dx
            if cy < lo_y or cy > hi_y or cx < lo_x or cx > hi_x:
                continue
            if abs(cy - sy) > SEARCH or abs(cx - sx) > SEARCH:
                continue
            c = sad_int(cur, full, y, x, cy, cx, bh, bw, best) + (
                lam * (mv_bits(4 * cy - pmy) + mv_bits(4 * cx - pmx)) >> 4
            )
            if c < best:
                best, best_y, best_x = c, cy, cx
                moved = True
        if not moved:
            break
    my, mx = 4 * best_y, 4 * best_x
    luma_pred(planes, y, x, my, mx, bh, bw, scratch, 0, 0)
    best = satd_block(cur, y, x, scratch, 0, 0, bh, bw) + (
        lam * (mv_bits(my - pmy) + mv_bits(mx - pmx)) >> 4
    )
    for step in (2, 1):
        cy0, cx0 = my, mx
        for d in range(8):
            dy = (-1, -1, -1, 0, 0, 1, 1, 1)[d] * step
            dx = (-1, 0, 1, -1, 1, -1, 0, 1)[d] * step
            cy, cx = cy0 + dy, cx0 + dx
            if cy < 4 * lo_y or cy > 4 * hi_y or cx < 4 * lo_x or cx > 4 * hi_x:
                continue
            luma_pred(planes, y, x, cy, cx, bh, bw, scratch, 0, 0)
            c = satd_block(cur, y, x, scratch, 0, 0, bh, bw) + (
                lam * (mv_bits(cy - pmy) + mv_bits(cx - pmx)) >> 4
            )
            if c < best:
                best, my, mx = c, cy, cx
    return my, mx, best


@numba.njit(cache=True)
def _quarter(
    p: NDArray[np.uint8], y0: int, x0: int, h: int, w: int
) -> NDArray[np.int32]:  # pragma: no cover
    out = np.zeros((h // 4, w // 4), np.int32)
    for y in range(h // 4):
        for x in range(w // 4):
            s = 0
            for j in range(4):
                for i in range(4):
                    s += np.int32(p[y0 + 4 * y + j, x0 + 4 * x + i])
            out[y, x] = s
    return out


@numba.njit(cache=True)
def coarse_field(  # pragma: no cover - compiled
    cur: NDArray[np.uint8], planes: NDArray[np.uint8], reach: int
) -> NDArray[np.int32]:
    """Per-macroblock vectors (quarter samples) from a full search at quarter resolution.

    Both pictures are reduced 4x (sums of 4x4); each macroblock (4x4 there) is matched over
    +-``reach`` reduced samples (+-4 ``reach`` luma samples; every other offset, then the
    neighbours of the best): candidates for the fine search that a local descent from the
    neighbours' vectors would miss (fast motion).
    """
    h, w = cur.shape
    small = _quarter(cur, 0, 0, h, w)
    ref = _quarter(planes[0], PAD, PAD, h, w)
    sh, sw = small.shape
    mbh, mbw = h // 16, w // 16
    out = np.zeros((mbh, mbw, 2), np.int32)
    for my in range(mbh):
        for mx in range(mbw):
            y0, x0 = 4 * my, 4 * mx
            best, by, bx = 1 << 60, 0, 0
            # every other offset over the whole reach, then the 8 around the best
            for stage in range(2):
                cy, cx = by, bx
                span = reach if stage == 0 else 1
                step = 2 if stage == 0 else 1
                for dy in range(-span, span + 1, step):
                    yy = cy + dy
                    if y0 + yy < 0 or y0 + yy + 4 > sh:
                        continue
                    for dx in range(-span, span + 1, step):
                        xx = cx + dx
                        if x0 + xx < 0 or x0 + xx + 4 > sw:
                            continue
                        s = 0
                        for j in range(4):
                            for i in range(4):
                                s += abs(small[y0 + j, x0 + i] - ref[y0 + yy + j, x0 + xx + i])
                        s += 16 * (abs(yy) + abs(xx))
                        if s < best:
                            best, by, bx = s, yy, xx
            out[my, mx, 0], out[my, mx, 1] = 16 * by, 16 * bx
    return out
