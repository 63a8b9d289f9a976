"""One picture of the seed's lossy coder: macroblock syntax, reconstruction, and the
encoder's decisions (section 4's "extension of H.264"), compiled with numba.

A picture is coded in 16x16 macroblocks (8x8 per chroma plane, 4:2:0) in raster order.

- **I pictures**: every 4x4 luma block is predicted by one of H.264's nine modes from the
  reconstructed samples left, above and on the diagonals, every 8x8 chroma block by DC,
  horizontal or vertical; the residual goes through the 4x4 integer transform and the
  QP quantiser. The DC coefficients are not in the blocks: the blocks' DC levels form the
  DC planes, coded first by :mod:`shared.codec.dcplane` (5/3 wavelet, zerotrees), and each
  block's prediction is shifted to its decoded DC (``d00 = level * unit - 4 * sum(pred)``).
- **P pictures**: one reference (the last I or P); per macroblock skip (the predicted
  vector, no residual), one vector, four 8x8 vectors, or intra (DC in the blocks).
- **B pictures**: past and future references, never referenced themselves; per macroblock
  skip (both predicted vectors averaged, no residual), forward, backward, bi-predicted, or
  intra.

Vectors are predicted from the neighbours' (H.264's median rule on an 8x8 grid) and coded
as differences. Decisions minimise ``SSD + lambda * bits`` (H.264's reference lambda
``0.85 * 2 ** ((QP - 12) / 3)``) with estimated bits; the syntax is then coded and the
macroblock rebuilt by the same routine the decoder runs, so the encoder's reconstruction
is the decoder's by construction. Macroblocks inside the region of interest (``roi``) are
not coded at all: both sides hold their exact samples from the lossless layer.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec import dcplane, intra, motion, residual
from shared.codec.residual import block_cost, code_block
from shared.codec.symbols import bit, signed
from shared.codec.transform import ZIGZAG, dequantise, forward, inverse, quantise

KIND_I, KIND_P, KIND_B = 0, 1, 2
SKIP, P16, P8, INTRA, ROI, B_L0, B_L1, B_BI, B_DIRECT, I16, P16X8, P8X16 = range(12)
N_TYPES = 12

RES = 0
SKIPC = RES + residual.N_CONTEXTS
TYPEC = SKIPC + 3
MVDC = TYPEC + 8
IMODEC = MVDC + 20
CMODEC = IMODEC + 4
CBPL = CMODEC + 2
CBPC = CBPL + 4
DCP = CBPC + 3
I16C = DCP + 3 * dcplane.N_CONTEXTS
N_CONTEXTS = I16C + 3

#: Intra is tried in P and B pictures where the best 16x16 intra prediction's SATD is
#: below this many times the best inter prediction's (the rest are left inter: speed).
INTRA_LOOK = 2.0
#: Partitions are searched only where the best single vector's cost (SATD + vector
#: bits) is above this (3 per sample): elsewhere one vector is good enough (speed).
SPLIT_FROM = 16 * 16 * 3
#: Decimation scores of a lone +-1 level by the zeros before it (x264's table).
_DECIMATE = np.array([3, 2, 2, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0], np.int64)


class Grids:
    """Per-picture state both sides keep: macroblock types, intra modes, coded flags,
    vectors. Arrays only, so it passes into the kernels as a tuple (see :meth:`arrays`)."""

    def __init__(self, height: int, width: int) -> None:
        mbh, mbw = height // 16, width // 16
        self.mbt = np.full((mbh, mbw), -1, np.int32)
        self.cbp = np.zeros((2 * mbh, 2 * mbw), np.uint8)
        self.cbpc = np.zeros((mbh, mbw), np.uint8)
        self.imode = np.full((4 * mbh, 4 * mbw), -1, np.int32)
        self.nzl = np.zeros((4 * mbh, 4 * mbw), np.uint8)
        self.nzc = np.zeros((2, 2 * mbh, 2 * mbw), np.uint8)
        self.mvg = np.zeros((2, 2 * mbh, 2 * mbw, 2), np.int32)
        self.hasg = np.zeros((2, 2 * mbh, 2 * mbw), np.uint8)


# ----------------------------------------------------------------------------- syntax


@numba.njit(cache=True)
def mv_pred(  # pragma: no cover - compiled
    mvg: NDArray[np.int32],
    hasg: NDArray[np.uint8],
    lst: int,
    gy: int,
    gx: int,
    w8: int,
    gmby0: int,
    gmbx0: int,
) -> tuple[int, int]:
    """H.264's vector predictor of the partition at 8x8-grid (gy, gx), ``w8`` wide."""
    gw = hasg.shape[2]
    a_ok = gx >= 1 and hasg[lst, gy, gx - 1] == 1
    b_ok = gy >= 1 and hasg[lst, gy - 1, gx] == 1
    cy, cx = gy - 1, gx + w8
    c_exists = cy >= 0 and cx < gw and (cy < gmby0 or cx < gmbx0 + 2)
    if not c_exists:
        cx = gx - 1
        c_exists = cy >= 0 and cx >= 0
    c_ok = c_exists and hasg[lst, cy, cx] == 1
    ay = mvg[lst, gy, gx - 1, 0] if a_ok else 0
    ax = mvg[lst, gy, gx - 1, 1] if a_ok else 0
    by = mvg[lst, gy - 1, gx, 0] if b_ok else 0
    bx = mvg[lst, gy - 1, gx, 1] if b_ok else 0
    c_y = mvg[lst, cy, cx, 0] if c_ok else 0
    c_x = mvg[lst, cy, cx, 1] if c_ok else 0
    n = int(a_ok) + int(b_ok) + int(c_ok)
    if n == 1:
        if a_ok:
            return ay, ax
        if b_ok:
            return by, bx
        return c_y, c_x
    my = max(min(ay, by), min(max(ay, by), c_y))
    mx = max(min(ax, bx), min(max(ax, bx), c_x))
    return my, mx


@numba.njit(cache=True)
def direct_vectors(  # pragma: no cover - compiled
    kind: int,
    mvg: NDArray[np.int32],
    hasg: NDArray[np.uint8],
    gy0: int,
    gx0: int,
    mv: NDArray[np.int32],
) -> int:
    """The vectors of a skipped (or B direct) macroblock into ``mv``; returns the lists it
    predicts from (bit 0: past, bit 1: future). In B pictures a list none of the
    neighbours uses is left out (H.264's spatial direct rule); neither: both, zero."""
    lists = 0
    for lst in range(2 if kind == KIND_B else 1):
        py, px = mv_pred(mvg, hasg, lst, gy0, gx0, 2, gy0, gx0)
        for p in range(4):
            mv[lst, p, 0], mv[lst, p, 1] = py, px
        gw = hasg.shape[2]
        seen = (gx0 >= 1 and hasg[lst, gy0, gx0 - 1] == 1) or (
            gy0 >= 1 and hasg[lst, gy0 - 1, gx0] == 1
        )
        seen = seen or (gy0 >= 1 and gx0 + 2 < gw and hasg[lst, gy0 - 1, gx0 + 2] == 1)
        if seen or kind != KIND_B:
            lists |= 1 << lst
    return lists if lists else 3


@numba.njit(cache=True, inline="always")
def _half(t: int, k: int, gy0: int, gx0: int) -> tuple[int, int, int, int, int]:  # pragma: no cover
    """Partition ``k`` of a 16x8 (two rows) or 8x16 (two columns) macroblock: its 8x8-grid
    corner, width in 8x8 cells, and the two cells it covers (raster in the macroblock)."""
    if t == P16X8:
        return gy0 + k, gx0, 2, 2 * k, 2 * k + 1
    return gy0, gx0 + k, 1, k, k + 2


#: The fewest adaptive decisions a macroblock of an I picture codes (:func:`syntax_mb`): the
#: I16 flag, two I16 mode bits (a 4x4-predicted macroblock has 16 mode flags), the chroma
#: mode flag, four luma coded-block bits and the chroma one. With
#: :func:`shared.codec.rangecoder.min_bytes_read` it gives the least payload an I picture
#: of a given size can have.
I_MB_MIN_DECISIONS = 1 + 2 + 1 + 4 + 1
#: Bytes the picture decoder may read past the end of a payload and still accept it. A
#: decode that has read more stops at once (:func:`code_picture`): the picture is refused
#: whatever follows, so a payload far shorter than its claimed picture costs work in
#: proportion to the bytes it has, not to the picture's size.
OVERRUN_SLACK = 2


@numba.njit(cache=True)
def syntax_mb(  # pragma: no cover - compiled
    kind: int,
    dcp: bool,
    decode: bool,
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    mby: int,
    mbx: int,
    mbt: NDArray[np.int32],
    cbpg: NDArray[np.uint8],
    cbpcg: NDArray[np.uint8],
    imode: NDArray[np.int32],
    nzl: NDArray[np.uint8],
    nzc: NDArray[np.uint8],
    mvg: NDArray[np.int32],
    hasg: NDArray[np.uint8],
    info: NDArray[np.int32],
    modes: NDArray[np.int32],
    mv: NDArray[np.int32],
    lv: NDArray[np.int32],
) -> None:
    """Code (or parse) one macroblock's syntax; updates the grids. See the module."""
    t = info[0]
    gy0, gx0 = 2 * mby, 2 * mbx
    if kind != KIND_I:
        sctx = 0
        if mbx >= 1 and mbt[mby, mbx - 1] == SKIP:
            sctx += 1
        if mby >= 1 and mbt[mby - 1, mbx] == SKIP:
            sctx += 1
        if bit(st, buf, model, SKIPC + sctx, 1 if t == SKIP else 0, decode):
            t = SKIP
        elif bit(st, buf, model, TYPEC, 1 if (t == INTRA or t == I16) else 0, decode):
            t = I16 if bit(st, buf, model, I16C, 1 if t == I16 else 0, decode) else INTRA
        elif kind == KIND_P:
            split = t == P8 or t == P16X8 or t == P8X16
            if not bit(st, buf, model, TYPEC + 1, 1 if split else 0, decode):
                t = P16
            elif bit(st, buf, model, TYPEC + 6, 1 if t == P8 else 0, decode):
                t = P8
            else:
                t = (
                    P8X16
                    if bit(st, buf, model, TYPEC + 7, 1 if t == P8X16 else 0, decode)
                    else P16X8
                )
        elif bit(st, buf, model, TYPEC + 4, 1 if t == B_DIRECT else 0, decode):
            t = B_DIRECT
        elif bit(st, buf, model, TYPEC + 2, 1 if t == B_BI else 0, decode):
            t = B_BI
        else:
            t = B_L1 if bit(st, buf, model, TYPEC + 3, 1 if t == B_L1 else 0, decode) else B_L0
    else:
        t = I16 if bit(st, buf, model, I16C, 1 if t == I16 else 0, decode) else INTRA
    info[0] = t
    mbt[mby, mbx] = t
    for j in range(4):
        for i in range(4):
            imode[4 * mby + j, 4 * mbx + i] = -1
    if t == SKIP or t == B_DIRECT:  # the predicted vectors, nothing coded
        lists = direct_vectors(kind, mvg, hasg, gy0, gx0, mv)
        info[1] = lists
        for lst in range(2):
            if not (lists >> lst) & 1:
                continue
            for p in range(4):
                mvg[lst, gy0 + p // 2, gx0 + p % 2, 0] = mv[lst, p, 0]
                mvg[lst, gy0 + p // 2, gx0 + p % 2, 1] = mv[lst, p, 1]
                hasg[lst, gy0 + p // 2, gx0 + p % 2] = 1
    if t == SKIP:
        for j in range(4):
            for i in range(4):
                nzl[4 * mby + j, 4 * mbx + i] = 0
        for c in range(2):
            for j in range(2):
                for i in range(2):
                    nzc[c, gy0 + j, gx0 + i] = 0
        for q in range(4):
            cbpg[gy0 + q // 2, gx0 + q % 2] = 0
        cbpcg[mby, mbx] = 0
        info[2], info[3] = 0, 0
        return
    if t == P16 or t == B_L0 or t == B_L1 or t == B_BI:
        for lst in range(2):
            if (lst == 0 and t == B_L1) or (lst == 1 and (t == P16 or t == B_L0)):
                continue
            py, px = mv_pred(mvg, hasg, lst, gy0, gx0, 2, gy0, gx0)
            dy = signed(st, buf, model, MVDC, 9, 12, mv[lst, 0, 0] - py, decode)
            dx = signed(st, buf, model, MVDC + 10, 9, 12, mv[lst, 0, 1] - px, decode)
            for p in range(4):
                mv[lst, p, 0], mv[lst, p, 1] = py + dy, px + dx
                mvg[lst, gy0 + p // 2, gx0 + p % 2, 0] = py + dy
                mvg[lst, gy0 + p // 2, gx0 + p % 2, 1] = px + dx
                hasg[lst, gy0 + p // 2, gx0 + p % 2] = 1
    elif t == P8:
        for p in range(4):
            gy, gx = gy0 + p // 2, gx0 + p % 2
            py, px = mv_pred(mvg, hasg, 0, gy, gx, 1, gy0, gx0)
            dy = signed(st, buf, model, MVDC, 9, 12, mv[0, p, 0] - py, decode)
            dx = signed(st, buf, model, MVDC + 10, 9, 12, mv[0, p, 1] - px, decode)
            mv[0, p, 0], mv[0, p, 1] = py + dy, px + dx
            mvg[0, gy, gx, 0], mvg[0, gy, gx, 1] = py + dy, px + dx
            hasg[0, gy, gx] = 1
    elif t == P16X8 or t == P8X16:
        for k in range(2):
            gy, gx, w8, c0, c1 = _half(t, k, gy0, gx0)
            py, px = mv_pred(mvg, hasg, 0, gy, gx, w8, gy0, gx0)
            dy = signed(st, buf, model, MVDC, 9, 12, mv[0, c0, 0] - py, decode)
            dx = signed(st, buf, model, MVDC + 10, 9, 12, mv[0, c0, 1] - px, decode)
            for c in (c0, c1):
                mv[0, c, 0], mv[0, c, 1] = py + dy, px + dx
                mvg[0, gy0 + c // 2, gx0 + c % 2, 0] = py + dy
                mvg[0, gy0 + c // 2, gx0 + c % 2, 1] = px + dx
                hasg[0, gy0 + c // 2, gx0 + c % 2] = 1
    elif t == INTRA:
        for b in range(16):
            y4, x4 = 4 * mby + b // 4, 4 * mbx + b % 4
            if y4 == 0 or x4 == 0:
                mpm = intra.DC
            else:
                ml = imode[y4, x4 - 1]
                mt = imode[y4 - 1, x4]
                mpm = min(ml if ml >= 0 else intra.DC, mt if mt >= 0 else intra.DC)
            m = modes[b]
            if bit(st, buf, model, IMODEC, 1 if m == mpm else 0, decode):
                m = mpm
            else:
                rem = m if m < mpm else m - 1
                r = bit(st, buf, model, IMODEC + 1, rem & 1, decode)
                r |= bit(st, buf, model, IMODEC + 2, (rem >> 1) & 1, decode) << 1
                r |= bit(st, buf, model, IMODEC + 3, (rem >> 2) & 1, decode) << 2
                m = r if r < mpm else r + 1
            modes[b] = m
            imode[y4, x4] = m
    elif t == I16:
        m = modes[0]
        m = bit(st, buf, model, I16C + 1, m & 1, decode) | (
            bit(st, buf, model, I16C + 2, (m >> 1) & 1, decode) << 1
        )
        modes[0] = m
    if t == INTRA or t == I16:
        cm = info[1]
        if bit(st, buf, model, CMODEC, 1 if cm != 0 else 0, decode):
            cm = 2 if bit(st, buf, model, CMODEC + 1, 1 if cm == 2 else 0, decode) else 1
        else:
            cm = 0
        info[1] = cm
    # coded block pattern: one bit per 8x8 luma quadrant, one for chroma
    cbp = info[2]
    out = 0
    for q in range(4):
        gy, gx = gy0 + q // 2, gx0 + q % 2
        left = cbpg[gy, gx - 1] if gx >= 1 else 0
        top = cbpg[gy - 1, gx] if gy >= 1 else 0
        b = bit(st, buf, model, CBPL + left + 2 * top, (cbp >> q) & 1, decode)
        cbpg[gy, gx] = b
        out |= b << q
    info[2] = out
    cl = cbpcg[mby, mbx - 1] if mbx >= 1 else 0
    ct = cbpcg[mby - 1, mbx] if mby >= 1 else 0
    cc = bit(st, buf, model, CBPC + cl + ct, info[3], decode)
    info[3] = cc
    cbpcg[mby, mbx] = cc
    cat = residual.CAT_LUMA_AC if kind == KIND_I else residual.CAT_LUMA
    start = 1 if dcp else 0
    for b in range(16):
        y4, x4 = 4 * mby + b // 4, 4 * mbx + b % 4
        q = (b // 8) * 2 + (b % 4) // 2
        nz = 0
        if (out >> q) & 1:
            nb = (nzl[y4, x4 - 1] if x4 >= 1 else 0) + (nzl[y4 - 1, x4] if y4 >= 1 else 0)
            nz = code_block(st, buf, model, RES, cat, nb, lv[b], start, decode)
        elif decode:
            lv[b, :] = 0
        nzl[y4, x4] = nz
    ccat = residual.CAT_CHROMA_AC if kind == KIND_I else residual.CAT_CHROMA
    for c in range(2):
        for b in range(4):
            y8, x8 = gy0 + b // 2, gx0 + b % 2
            nz = 0
            if cc:
                nb = (nzc[c, y8, x8 - 1] if x8 >= 1 else 0) + (nzc[c, y8 - 1, x8] if y8 >= 1 else 0)
                nz = code_block(st, buf, model, RES, ccat, nb, lv[16 + 4 * c + b], start, decode)
            elif decode:
                lv[16 + 4 * c + b, :] = 0
            nzc[c, y8, x8] = nz


# ----------------------------------------------------------------------- reconstruction


@numba.njit(cache=True, inline="always")
def _avail4(
    y: int, x: int, by: int, bx: int, width: int
) -> tuple[bool, bool, bool]:  # pragma: no cover
    """(top, left, top-right) availability of the 4x4 block (by, bx) of the MB at (y, x)."""
    yy, xx = y + 4 * by, x + 4 * bx
    top = yy > 0
    left = xx > 0
    if by == 0:
        tr = top and xx + 4 < width
    else:
        tr = bx < 3
    return top, left, tr


@numba.njit(cache=True)
def _add_block(  # pragma: no cover - compiled
    rec: NDArray[np.uint8],
    yy: int,
    xx: int,
    pred: NDArray[np.int32],
    py: int,
    px: int,
    r: NDArray[np.int32],
    with_residual: bool,
) -> None:
    for j in range(4):
        for i in range(4):
            v = pred[py + j, px + i] + (r[4 * j + i] if with_residual else 0)
            rec[yy + j, xx + i] = min(max(v, 0), 255)


@numba.njit(cache=True)
def intra_luma_block(  # pragma: no cover - compiled
    dcp: bool,
    rec: NDArray[np.uint8],
    yy: int,
    xx: int,
    top: bool,
    left: bool,
    tr: bool,
    mode: int,
    z: NDArray[np.int32],
    qp: int,
    dc_level: int,
    dc_unit: int,
    nb: NDArray[np.int32],
    p16: NDArray[np.int32],
    d: NDArray[np.int32],
    r: NDArray[np.int32],
) -> None:
    """Predict, dequantise and rebuild one intra 4x4 luma block into ``rec``."""
    intra.gather(rec, yy, xx, top, left, tr, nb)
    intra.predict4(nb, mode, top, left, p16)
    dequantise(z, qp, d)
    if dcp:
        s = 0
        for i in range(16):
            s += p16[i]
        d[0] = ((dc_level * dc_unit + 2) >> 2) - 4 * s
    inverse(d, r)
    for j in range(4):
        for i in range(4):
            rec[yy + j, xx + i] = min(max(p16[4 * j + i] + r[4 * j + i], 0), 255)


@numba.njit(cache=True)
def reconstruct_mb(  # pragma: no cover - compiled
    kind: int,
    dcp: bool,
    mby: int,
    mbx: int,
    info: NDArray[np.int32],
    modes: NDArray[np.int32],
    mv: NDArray[np.int32],
    lv: NDArray[np.int32],
    nzl: NDArray[np.uint8],
    nzc: NDArray[np.uint8],
    rec_y: NDArray[np.uint8],
    rec_u: NDArray[np.uint8],
    rec_v: NDArray[np.uint8],
    ref0: NDArray[np.uint8],
    ref0u: NDArray[np.uint8],
    ref0v: NDArray[np.uint8],
    ref1: NDArray[np.uint8],
    ref1u: NDArray[np.uint8],
    ref1v: NDArray[np.uint8],
    qp: int,
    qpc: int,
    dcq: NDArray[np.int32],
    dcu: NDArray[np.int32],
    dcv: NDArray[np.int32],
    unit: int,
    unitc: int,
    pred: NDArray[np.int32],
) -> None:
    """Rebuild one macroblock from its syntax (the decoder's routine; the encoder runs it
    too). ``pred`` is (16, 16) scratch; ``dc*`` the I picture's DC levels."""
    t = info[0]
    y, x = 16 * mby, 16 * mbx
    width = rec_y.shape[1]
    nb = np.empty(13, np.int32)
    p16 = np.empty(16, np.int32)
    d = np.empty(16, np.int32)
    r = np.empty(16, np.int32)
    if t == I16:
        intra.predict16(rec_y, y, x, modes[0], y > 0, x > 0, pred)
        for b in range(16):
            by, bx = b // 4, b % 4
            dequantise(lv[b], qp, d)
            if dcp:
                s = 0
                for j in range(4):
                    for i in range(4):
                        s += pred[4 * by + j, 4 * bx + i]
                d[0] = ((dcq[4 * mby + by, 4 * mbx + bx] * unit + 2) >> 2) - 4 * s
            inverse(d, r)
            _add_block(rec_y, y + 4 * by, x + 4 * bx, pred, 4 * by, 4 * bx, r, True)
    if t == INTRA:
        for b in range(16):
            by, bx = b // 4, b % 4
            top, left, tr = _avail4(y, x, by, bx, width)
            intra_luma_block(
                dcp,
                rec_y,
                y + 4 * by,
                x + 4 * bx,
                top,
                left,
                tr,
                modes[b],
                lv[b],
                qp,
                dcq[4 * mby + by, 4 * mbx + bx] if dcp else 0,
                unit,
                nb,
                p16,
                d,
                r,
            )
    if t == INTRA or t == I16:
        cy, cx = 8 * mby, 8 * mbx
        for c in range(2):
            rc = rec_u if c == 0 else rec_v
            dcc = dcu if c == 0 else dcv
            intra.predict_chroma(rc, cy, cx, info[1], cy > 0, cx > 0, pred)
            for b in range(4):
                by, bx = b // 2, b % 2
                dequantise(lv[16 + 4 * c + b], qpc, d)
                if dcp:
                    s = 0
                    for j in range(4):
                        for i in range(4):
                            s += pred[4 * by + j, 4 * bx + i]
                    d[0] = ((dcc[2 * mby + by, 2 * mbx + bx] * unitc + 2) >> 2) - 4 * s
                inverse(d, r)
                _add_block(rc, cy + 4 * by, cx + 4 * bx, pred, 4 * by, 4 * bx, r, True)
        return
    # inter: luma prediction per partition
    use0 = t == P16 or t == P8 or t == P16X8 or t == P8X16 or t == B_L0 or t == B_BI
    use1 = t == B_L1 or t == B_BI
    if t == SKIP or t == B_DIRECT:
        use0, use1 = (info[1] & 1) == 1, (info[1] & 2) == 2
    scratch = np.empty((16, 16), np.int32)
    parts = 4 if (t == P8 or t == P16X8 or t == P8X16) else 1  # 8x8 cells, each its vector
    size = 8 if parts == 4 else 16
    for p in range(parts):
        oy, ox = 8 * (p // 2), 8 * (p % 2)
        if use0:
            motion.luma_pred(
                ref0, y + oy, x + ox, mv[0, p, 0], mv[0, p, 1], size, size, pred, oy, ox
            )
        if use1:
            dst = scratch if use0 else pred
            motion.luma_pred(
                ref1, y + oy, x + ox, mv[1, p, 0], mv[1, p, 1], size, size, dst, oy, ox
            )
            if use0:
                for j in range(size):
                    for i in range(size):
                        pred[oy + j, ox + i] = (
                            pred[oy + j, ox + i] + scratch[oy + j, ox + i] + 1
                        ) >> 1
    for b in range(16):
        by, bx = b // 4, b % 4
        coded = t != SKIP and nzl[4 * mby + by, 4 * mbx + bx] == 1
        if coded:
            dequantise(lv[b], qp, d)
            inverse(d, r)
        _add_block(rec_y, y + 4 * by, x + 4 * bx, pred, 4 * by, 4 * bx, r, coded)
    cy, cx = 8 * mby, 8 * mbx
    csize = size // 2
    for c in range(2):
        rc = rec_u if c == 0 else rec_v
        r0c = ref0u if c == 0 else ref0v
        r1c = ref1u if c == 0 else ref1v
        for p in range(parts):
            oy, ox = 4 * (p // 2), 4 * (p % 2)
            if use0:
                motion.chroma_pred(
                    r0c, cy + oy, cx + ox, mv[0, p, 0], mv[0, p, 1], csize, csize, pred, oy, ox
                )
            if use1:
                dst = scratch if use0 else pred
                motion.chroma_pred(
                    r1c, cy + oy, cx + ox, mv[1, p, 0], mv[1, p, 1], csize, csize, dst, oy, ox
                )
                if use0:
                    for j in range(csize):
                        for i in range(csize):
                            pred[oy + j, ox + i] = (
                                pred[oy + j, ox + i] + scratch[oy + j, ox + i] + 1
                            ) >> 1
        for b in range(4):
            by, bx = b // 2, b % 2
            coded = t != SKIP and nzc[c, 2 * mby + by, 2 * mbx + bx] == 1
            if coded:
                dequantise(lv[16 + 4 * c + b], qpc, d)
                inverse(d, r)
            _add_block(rc, cy + 4 * by, cx + 4 * bx, pred, 4 * by, 4 * bx, r, coded)


# ---------------------------------------------------------------------------- encoder


@numba.njit(cache=True)
def _residual_levels(  # pragma: no cover - compiled
    cur: NDArray[np.uint8],
    yy: int,
    xx: int,
    pred: NDArray[np.int32],
    py: int,
    px: int,
    qp: int,
    deadzone: int,
    start: int,
    z: NDArray[np.int32],
    tmp: NDArray[np.int32],
    w: NDArray[np.int32],
) -> int:
    for j in range(4):
        for i in range(4):
            tmp[4 * j + i] = np.int32(cur[yy + j, xx + i]) - pred[py + j, px + i]
    forward(tmp, w)
    return quantise(w, qp, deadzone, start, z)


@numba.njit(cache=True)
def _decimate_score(z: NDArray[np.int32]) -> int:  # pragma: no cover - compiled
    """x264's decimation score: large when the block is worth its bits."""
    score = 0
    run = 0
    for i in range(16):
        a = abs(z[ZIGZAG[i]])
        if a == 0:
            run += 1
            continue
        if a > 1:
            return 99
        score += _DECIMATE[run] if run < 16 else 0
        run = 0
    return score


@numba.njit(cache=True)
def _inter_levels(  # pragma: no cover - compiled
    cur_y: NDArray[np.uint8],
    cur_u: NDArray[np.uint8],
    cur_v: NDArray[np.uint8],
    mby: int,
    mbx: int,
    predl: NDArray[np.int32],
    predu: NDArray[np.int32],
    predv: NDArray[np.int32],
    qp: int,
    qpc: int,
    lv: NDArray[np.int32],
    info: NDArray[np.int32],
    model: NDArray[np.int32],
) -> int:
    """Levels of an inter macroblock's residual (with decimation); returns estimated bits/16."""
    tmp = np.empty(16, np.int32)
    w = np.empty(16, np.int32)
    y, x = 16 * mby, 16 * mbx
    bits = 0
    total = 0
    qscore = np.zeros(4, np.int64)
    for b in range(16):
        by, bx = b // 4, b % 4
        _residual_levels(
            cur_y, y + 4 * by, x + 4 * bx, predl, 4 * by, 4 * bx, qp, 1, 0, lv[b], tmp, w
        )
        qscore[(by // 2) * 2 + bx // 2] += _decimate_score(lv[b])
    for q in range(4):
        if qscore[q] < 4:
            for b in range(16):
                if (b // 8) * 2 + (b % 4) // 2 == q:
                    lv[b, :] = 0
            qscore[q] = 0
        total += qscore[q]
    if total < 6:
        lv[:16, :] = 0
    cbp = 0
    for b in range(16):
        for i in range(16):
            if lv[b, i] != 0:
                cbp |= 1 << ((b // 8) * 2 + (b % 4) // 2)
                break
        bits += block_cost(model, RES, residual.CAT_LUMA, 1, lv[b], 0)
    cy, cx = 8 * mby, 8 * mbx
    cscore = 0
    for c in range(2):
        pc = predu if c == 0 else predv
        cur = cur_u if c == 0 else cur_v
        for b in range(4):
            by, bx = b // 2, b % 2
            _residual_levels(
                cur,
                cy + 4 * by,
                cx + 4 * bx,
                pc,
                4 * by,
                4 * bx,
                qpc,
                1,
                0,
                lv[16 + 4 * c + b],
                tmp,
                w,
            )
            cscore += _decimate_score(lv[16 + 4 * c + b])
    if cscore < 7:
        lv[16:, :] = 0
    cc = 0
    for b in range(16, 24):
        for i in range(16):
            if lv[b, i] != 0:
                cc = 1
                break
        bits += block_cost(model, RES, residual.CAT_CHROMA, 1, lv[b], 0)
    info[2], info[3] = cbp, cc
    return bits + 16 * 5


@numba.njit(cache=True)
def _trim_levels(  # pragma: no cover - compiled
    cur_y: NDArray[np.uint8],
    cur_u: NDArray[np.uint8],
    cur_v: NDArray[np.uint8],
    y: int,
    x: int,
    pl: NDArray[np.int32],
    pu: NDArray[np.int32],
    pv: NDArray[np.int32],
    lv: NDArray[np.int32],
    qp: int,
    qpc: int,
    lam: float,
    model: NDArray[np.int32],
    info: NDArray[np.int32],
) -> None:
    """Rate-distortion trimming of an inter macroblock's levels: the last few +-1 levels of
    each block are dropped where the bits saved outweigh the error added (a light trellis).
    Updates the coded block pattern in ``info``."""
    d = np.empty(16, np.int32)
    r = np.empty(16, np.int32)
    res = np.empty(16, np.int32)
    for b in range(24):
        if b < 16:
            cur, p, py, px, q, oy, ox, cat = (
                cur_y,
                pl,
                4 * (b // 4),
                4 * (b % 4),
                qp,
                y,
                x,
                residual.CAT_LUMA,
            )
        else:
            c = (b - 16) // 4
            k = (b - 16) % 4
            cur = cur_u if c == 0 else cur_v
            p = pu if c == 0 else pv
            py, px, q, oy, ox, cat = (
                4 * (k // 2),
                4 * (k % 2),
                qpc,
                y // 2,
                x // 2,
                residual.CAT_CHROMA,
            )
        z = lv[b]
        nz = 0
        for i in range(16):
            if z[i] != 0:
                nz += 1
        if nz == 0:
            continue
        for j in range(4):
            for i in range(4):
                res[4 * j + i] = np.int32(cur[oy + py + j, ox + px + i]) - p[py + j, px + i]
        best = _block_rd(z, res, q, lam, model, cat, d, r)
        trials = 0
        for si in range(15, -1, -1):
            pos = ZIGZAG[si]
            if z[pos] == 0:
                continue
            if abs(z[pos]) != 1 or trials == 3:
                break
            trials += 1
            keep = z[pos]
            z[pos] = 0
            c2 = _block_rd(z, res, q, lam, model, cat, d, r)
            if c2 < best:
                best = c2
            else:
                z[pos] = keep
    cbp, cc = 0, 0
    for b in range(24):
        for i in range(16):
            if lv[b, i] != 0:
                if b < 16:
                    cbp |= 1 << ((b // 8) * 2 + (b % 4) // 2)
                else:
                    cc = 1
                break
    info[2], info[3] = cbp, cc


@numba.njit(cache=True)
def _block_rd(  # pragma: no cover - compiled
    z: NDArray[np.int32],
    res: NDArray[np.int32],
    q: int,
    lam: float,
    model: NDArray[np.int32],
    cat: int,
    d: NDArray[np.int32],
    r: NDArray[np.int32],
) -> float:
    """SSD of the residual ``res`` rebuilt from levels ``z`` + lambda x their bits."""
    dequantise(z, q, d)
    inverse(d, r)
    ssd = 0
    for i in range(16):
        e = res[i] - r[i]
        ssd += e * e
    return ssd + lam * block_cost(model, RES, cat, 1, z, 0) / 16.0


@numba.njit(cache=True)
def _decide_intra(  # pragma: no cover - compiled
    kind: int,
    dcp: bool,
    cur_y: NDArray[np.uint8],
    cur_u: NDArray[np.uint8],
    cur_v: NDArray[np.uint8],
    rec_y: NDArray[np.uint8],
    rec_u: NDArray[np.uint8],
    rec_v: NDArray[np.uint8],
    mby: int,
    mbx: int,
    imode: NDArray[np.int32],
    qp: int,
    qpc: int,
    dcq: NDArray[np.int32],
    dcu: NDArray[np.int32],
    dcv: NDArray[np.int32],
    unit: int,
    unitc: int,
    lam: float,
    info: NDArray[np.int32],
    modes: NDArray[np.int32],
    lv: NDArray[np.int32],
    pred: NDArray[np.int32],
    model: NDArray[np.int32],
) -> float:
    """Choose the 4x4 modes (rate-distortion per block) and the chroma mode; writes the
    reconstruction into ``rec_*`` as it goes; returns the estimated cost."""
    y, x = 16 * mby, 16 * mbx
    width = rec_y.shape[1]
    nb = np.empty(13, np.int32)
    p16 = np.empty(16, np.int32)
    d = np.empty(16, np.int32)
    r = np.empty(16, np.int32)
    tmp = np.empty(16, np.int32)
    w = np.empty(16, np.int32)
    z = np.empty(16, np.int32)
    best_z = np.empty(16, np.int32)
    pre = np.empty(intra.N_MODES, np.int64)
    lam_sad = int(4.0 * np.sqrt(lam) * 4.0)  # transform-domain magnitudes are ~4x SATD
    start = 1 if dcp else 0
    cat = residual.CAT_LUMA_AC if kind == KIND_I else residual.CAT_LUMA
    ccat = residual.CAT_CHROMA_AC if kind == KIND_I else residual.CAT_CHROMA
    # 16x16 prediction first (it reads only the neighbours outside the macroblock)
    lv16 = np.zeros((16, 16), np.int32)
    j16, m16 = 1e30, intra.DC16
    best_satd = 1 << 60
    for m in range(4):
        if not intra.allowed16(m, y > 0, x > 0):
            continue
        intra.predict16(rec_y, y, x, m, y > 0, x > 0, pred)
        sa = motion.satd_block(cur_y, y, x, pred, 0, 0, 16, 16)
        if sa < best_satd:
            best_satd, m16 = sa, m
    intra.predict16(rec_y, y, x, m16, y > 0, x > 0, pred)
    ssd16, bits16 = 0, 48
    for b in range(16):
        by, bx = b // 4, b % 4
        _residual_levels(
            cur_y, y + 4 * by, x + 4 * bx, pred, 4 * by, 4 * bx, qp, 2, start, lv16[b], tmp, w
        )
        bits16 += block_cost(model, RES, cat, 1, lv16[b], start)
        dequantise(lv16[b], qp, d)
        if dcp:
            s = 0
            for j in range(4):
                for i in range(4):
                    s += pred[4 * by + j, 4 * bx + i]
            d[0] = ((dcq[4 * mby + by, 4 * mbx + bx] * unit + 2) >> 2) - 4 * s
        inverse(d, r)
        for j in range(4):
            for i in range(4):
                v = min(max(pred[4 * by + j, 4 * bx + i] + r[4 * j + i], 0), 255)
                e = np.int32(cur_y[y + 4 * by + j, x + 4 * bx + i]) - v
                ssd16 += e * e
    j16 = ssd16 + lam * bits16 / 16.0
    cost = 0.0
    bits = 0
    for b in range(16):
        by, bx = b // 4, b % 4
        yy, xx = y + 4 * by, x + 4 * bx
        top, left, tr = _avail4(y, x, by, bx, width)
        y4, x4 = 4 * mby + by, 4 * mbx + bx
        if y4 == 0 or x4 == 0:
            mpm = intra.DC
        else:
            ml = imode[y4, x4 - 1]
            mt = imode[y4 - 1, x4]
            mpm = min(ml if ml >= 0 else intra.DC, mt if mt >= 0 else intra.DC)
        intra.gather(rec_y, yy, xx, top, left, tr, nb)
        dc_level = dcq[y4, x4] if dcp else 0
        best, best_m, best_bits = 1e30, intra.DC, 0
        # pre-selection by the transformed residual's magnitude; rate-distortion for the
        # cheapest few (3 in I pictures, 2 in P and B)
        for m in range(intra.N_MODES):
            pre[m] = 1 << 60
            if not intra.allowed(m, top, left):
                continue
            intra.predict4(nb, m, top, left, p16)
            for j in range(4):
                for i in range(4):
                    tmp[4 * j + i] = np.int32(cur_y[yy + j, xx + i]) - p16[4 * j + i]
            forward(tmp, w)
            sa = 0
            for i in range(start, 16):
                sa += abs(w[i])
            pre[m] = sa + (lam_sad * (1 if m == mpm else 4) >> 2)
        chosen = np.argsort(pre)[: 3 if kind == KIND_I else 2]
        for m in chosen:
            if pre[m] >= 1 << 60:
                continue
            intra.predict4(nb, m, top, left, p16)
            for j in range(4):
                for i in range(4):
                    tmp[4 * j + i] = np.int32(cur_y[yy + j, xx + i]) - p16[4 * j + i]
            forward(tmp, w)
            quantise(w, qp, 2, start, z)
            dequantise(z, qp, d)
            if dcp:
                s = 0
                for i in range(16):
                    s += p16[i]
                d[0] = ((dc_level * unit + 2) >> 2) - 4 * s
            inverse(d, r)
            ssd = 0
            for i in range(16):
                v = min(max(p16[i] + r[i], 0), 255)
                e = np.int32(cur_y[yy + i // 4, xx + i % 4]) - v
                ssd += e * e
            eb = block_cost(model, RES, cat, 1, z, start) + (16 if m == mpm else 64)
            c = ssd + lam * eb / 16.0
            if c < best:
                best, best_m, best_bits = c, m, eb
                for i in range(16):
                    best_z[i] = z[i]
        modes[b] = best_m
        imode[y4, x4] = best_m
        for i in range(16):
            lv[b, i] = best_z[i]
        intra_luma_block(
            dcp, rec_y, yy, xx, top, left, tr, best_m, lv[b], qp, dc_level, unit, nb, p16, d, r
        )
        cost += best
        bits += best_bits
    # chroma: the mode with the smallest SATD over both planes
    cy, cx = 8 * mby, 8 * mbx
    best_cm, best_s = 0, 1 << 60
    for cm in range(3):
        if cm == intra.CHROMA_H and cx == 0:
            continue
        if cm == intra.CHROMA_V and cy == 0:
            continue
        s = 0
        for c in range(2):
            rc = rec_u if c == 0 else rec_v
            cur = cur_u if c == 0 else cur_v
            intra.predict_chroma(rc, cy, cx, cm, cy > 0, cx > 0, pred)
            s += motion.satd_block(cur, cy, cx, pred, 0, 0, 8, 8)
        if s < best_s:
            best_s, best_cm = s, cm
    info[1] = best_cm
    cbpc = 0
    chroma_bits = 0
    for c in range(2):
        rc = rec_u if c == 0 else rec_v
        cur = cur_u if c == 0 else cur_v
        dcc = dcu if c == 0 else dcv
        intra.predict_chroma(rc, cy, cx, best_cm, cy > 0, cx > 0, pred)
        for b in range(4):
            by, bx = b // 2, b % 2
            zz = lv[16 + 4 * c + b]
            n = _residual_levels(
                cur, cy + 4 * by, cx + 4 * bx, pred, 4 * by, 4 * bx, qpc, 2, start, zz, tmp, w
            )
            if n:
                cbpc = 1
            chroma_bits += block_cost(model, RES, ccat, 1, zz, start)
            dequantise(zz, qpc, d)
            if dcp:
                s = 0
                for j in range(4):
                    for i in range(4):
                        s += pred[4 * by + j, 4 * bx + i]
                d[0] = ((dcc[2 * mby + by, 2 * mbx + bx] * unitc + 2) >> 2) - 4 * s
            inverse(d, r)
            _add_block(rc, cy + 4 * by, cx + 4 * bx, pred, 4 * by, 4 * bx, r, True)
    cbp = 0
    for b in range(16):
        for i in range(16):
            if lv[b, i] != 0:
                cbp |= 1 << ((b // 8) * 2 + (b % 4) // 2)
                break
    info[0], info[2], info[3] = INTRA, cbp, cbpc
    if j16 < cost:
        info[0] = I16
        modes[0] = m16
        cbp = 0
        for b in range(16):
            for i in range(16):
                lv[b, i] = lv16[b, i]
                if lv16[b, i] != 0:
                    cbp |= 1 << ((b // 8) * 2 + (b % 4) // 2)
        info[2] = cbp
    ssd = 0
    for j in range(8):
        for i in range(8):
            e = np.int32(cur_u[cy + j, cx + i]) - np.int32(rec_u[cy + j, cx + i])
            f = np.int32(cur_v[cy + j, cx + i]) - np.int32(rec_v[cy + j, cx + i])
            ssd += e * e + f * f
    return min(cost, j16) + ssd + lam * (chroma_bits / 16.0 + 8.0)


@numba.njit(cache=True)
def _inter_pred(  # pragma: no cover - compiled
    t: int,
    kind: int,
    info: NDArray[np.int32],
    y: int,
    x: int,
    mv: NDArray[np.int32],
    ref0: NDArray[np.uint8],
    ref0u: NDArray[np.uint8],
    ref0v: NDArray[np.uint8],
    ref1: NDArray[np.uint8],
    ref1u: NDArray[np.uint8],
    ref1v: NDArray[np.uint8],
    pl: NDArray[np.int32],
    pu: NDArray[np.int32],
    pv: NDArray[np.int32],
    s: NDArray[np.int32],
    with_chroma: bool,
) -> None:
    """Luma (16, 16) and (``with_chroma``) chroma (8, 8) predictions of an inter type."""
    use0 = t == P16 or t == P8 or t == P16X8 or t == P8X16 or t == B_L0 or t == B_BI
    use1 = t == B_L1 or t == B_BI
    if t == SKIP or t == B_DIRECT:
        use0, use1 = (info[1] & 1) == 1, (info[1] & 2) == 2
    parts = 4 if (t == P8 or t == P16X8 or t == P8X16) else 1  # 8x8 cells, each its vector
    size = 8 if parts == 4 else 16
    for p in range(parts):
        oy, ox = 8 * (p // 2), 8 * (p % 2)
        if use0:
            motion.luma_pred(ref0, y + oy, x + ox, mv[0, p, 0], mv[0, p, 1], size, size, pl, oy, ox)
        if use1:
            motion.luma_pred(ref1, y + oy, x + ox, mv[1, p, 0], mv[1, p, 1], size, size, s, oy, ox)
            for j in range(size):
                for i in range(size):
                    pl[oy + j, ox + i] = (
                        (pl[oy + j, ox + i] + s[oy + j, ox + i] + 1) >> 1
                        if use0
                        else s[oy + j, ox + i]
                    )
        for c in range(2 if with_chroma else 0):
            pc = pu if c == 0 else pv
            r0c = ref0u if c == 0 else ref0v
            r1c = ref1u if c == 0 else ref1v
            cy, cx, cs = y // 2 + oy // 2, x // 2 + ox // 2, size // 2
            if use0:
                motion.chroma_pred(
                    r0c, cy, cx, mv[0, p, 0], mv[0, p, 1], cs, cs, pc, oy // 2, ox // 2
                )
            if use1:
                motion.chroma_pred(
                    r1c, cy, cx, mv[1, p, 0], mv[1, p, 1], cs, cs, s, oy // 2, ox // 2
                )
                for j in range(cs):
                    for i in range(cs):
                        a = pc[oy // 2 + j, ox // 2 + i]
                        bb = s[oy // 2 + j, ox // 2 + i]
                        pc[oy // 2 + j, ox // 2 + i] = (a + bb + 1) >> 1 if use0 else bb


@numba.njit(cache=True)
def _pred_ssd(  # pragma: no cover - compiled
    cur_y: NDArray[np.uint8],
    cur_u: NDArray[np.uint8],
    cur_v: NDArray[np.uint8],
    y: int,
    x: int,
    pl: NDArray[np.int32],
    pu: NDArray[np.int32],
    pv: NDArray[np.int32],
) -> int:
    s = 0
    for j in range(16):
        for i in range(16):
            e = np.int32(cur_y[y + j, x + i]) - pl[j, i]
            s += e * e
    for j in range(8):
        for i in range(8):
            e = np.int32(cur_u[y // 2 + j, x // 2 + i]) - pu[j, i]
            f = np.int32(cur_v[y // 2 + j, x // 2 + i]) - pv[j, i]
            s += e * e + f * f
    return s


@numba.njit(cache=True)
def _recon_ssd(  # pragma: no cover - compiled
    cur_y: NDArray[np.uint8],
    cur_u: NDArray[np.uint8],
    cur_v: NDArray[np.uint8],
    y: int,
    x: int,
    pl: NDArray[np.int32],
    pu: NDArray[np.int32],
    pv: NDArray[np.int32],
    lv: NDArray[np.int32],
    qp: int,
    qpc: int,
) -> int:
    """SSD of prediction + dequantised residual (what the decoder will show)."""
    d = np.empty(16, np.int32)
    r = np.empty(16, np.int32)
    s = 0
    for b in range(24):
        if b < 16:
            cur, p, py, px, q, oy, ox = cur_y, pl, 4 * (b // 4), 4 * (b % 4), qp, y, x
        else:
            c = (b - 16) // 4
            k = (b - 16) % 4
            cur = cur_u if c == 0 else cur_v
            p = pu if c == 0 else pv
            py, px, q, oy, ox = 4 * (k // 2), 4 * (k % 2), qpc, y // 2, x // 2
        nz = False
        for i in range(16):
            if lv[b, i] != 0:
                nz = True
                break
        if nz:
            dequantise(lv[b], q, d)
            inverse(d, r)
        for j in range(4):
            for i in range(4):
                v = p[py + j, px + i] + (r[4 * j + i] if nz else 0)
                v = min(max(v, 0), 255)
                e = np.int32(cur[oy + py + j, ox + px + i]) - v
                s += e * e
    return s


@numba.njit(cache=True)
def _candidates(  # pragma: no cover - compiled
    mvg: NDArray[np.int32],
    hasg: NDArray[np.uint8],
    lst: int,
    gy: int,
    gx: int,
    py: int,
    px: int,
    out: NDArray[np.int32],
) -> int:
    gh, gw = hasg.shape[1], hasg.shape[2]
    n = 0
    out[n, 0], out[n, 1] = py, px
    n += 1
    out[n, 0], out[n, 1] = 0, 0
    n += 1
    for k in range(3):
        yy = gy + (0, -1, -1)[k]
        xx = gx + (-1, 0, 2)[k]
        if 0 <= yy < gh and 0 <= xx < gw and hasg[lst, yy, xx]:
            out[n, 0], out[n, 1] = mvg[lst, yy, xx, 0], mvg[lst, yy, xx, 1]
            n += 1
    return n


@numba.njit(cache=True)
def code_picture(  # pragma: no cover - compiled
    kind: int,
    decode: bool,
    qp: int,
    qpc: int,
    cur_y: NDArray[np.uint8],
    cur_u: NDArray[np.uint8],
    cur_v: NDArray[np.uint8],
    rec_y: NDArray[np.uint8],
    rec_u: NDArray[np.uint8],
    rec_v: NDArray[np.uint8],
    roi: NDArray[np.uint8],
    ref0: NDArray[np.uint8],
    ref0u: NDArray[np.uint8],
    ref0v: NDArray[np.uint8],
    ref1: NDArray[np.uint8],
    ref1u: NDArray[np.uint8],
    ref1v: NDArray[np.uint8],
    dcq: NDArray[np.int32],
    dcu: NDArray[np.int32],
    dcv: NDArray[np.int32],
    geo_l: NDArray[np.int64],
    geo_c: NDArray[np.int64],
    dcp: bool,
    dcstep: int,
    lam: float,
    skip_bias: float,
    intra_bias: float,
    unit: int,
    unitc: int,
    mbt: NDArray[np.int32],
    cbpg: NDArray[np.uint8],
    cbpcg: NDArray[np.uint8],
    imode: NDArray[np.int32],
    nzl: NDArray[np.uint8],
    nzc: NDArray[np.uint8],
    mvg: NDArray[np.int32],
    hasg: NDArray[np.uint8],
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    stats: NDArray[np.int64],
) -> None:
    """Encode (or decode) one picture. ``rec_*`` hold the ROI macroblocks' exact samples on
    entry and the reconstruction on exit. With ``dcp`` (an I picture with DC planes)
    ``dcq/dcu/dcv`` hold the DC planes' quantised wavelet coefficients (the encoder's input;
    the decoder's output), dequantised (detail bands by ``dcstep``; the low band is at the
    fine step) and inverse transformed in place into
    the blocks' DC values, in 1/4 of ``unit`` / ``unitc``. ``stats[t]`` counts macroblocks
    by type.

    The references are (4, H + 2 PAD, W + 2 PAD) luma planes from
    :func:`shared.codec.motion.half_planes` and padded chroma.
    """
    mbh, mbw = roi.shape
    if dcp:
        for p in range(3):
            plane = dcq if p == 0 else (dcu if p == 1 else dcv)
            geo = geo_l if p == 0 else geo_c
            sub = model[DCP + p * dcplane.N_CONTEXTS : DCP + (p + 1) * dcplane.N_CONTEXTS]
            dcplane.code(plane, geo, decode, st, buf, sub)
            hl, wl = geo[geo.shape[0] - 1, 0], geo[geo.shape[0] - 1, 1]
            for yy in range(plane.shape[0]):
                for xx in range(plane.shape[1]):
                    if yy >= hl or xx >= wl:  # the low band is coded at the fine step
                        plane[yy, xx] *= dcstep
            dcplane.wavelet(plane, geo, True)
        if decode and st[3] > OVERRUN_SLACK:
            return  # ran off the payload (or a value out of range): refused, stop here
    lam_mv = int(16.0 * np.sqrt(lam))
    info = np.zeros(4, np.int32)
    modes = np.zeros(16, np.int32)
    mv = np.zeros((2, 4, 2), np.int32)
    lv = np.zeros((24, 16), np.int32)
    pred = np.zeros((16, 16), np.int32)
    # encoder scratch
    pl = np.zeros((16, 16), np.int32)
    pu = np.zeros((8, 8), np.int32)
    pv = np.zeros((8, 8), np.int32)
    sc = np.zeros((16, 16), np.int32)
    best_lv = np.zeros((24, 16), np.int32)
    best_info = np.zeros(4, np.int32)
    best_mv = np.zeros((2, 4, 2), np.int32)
    cmv = np.zeros((2, 4, 2), np.int32)
    cands = np.zeros((8, 2), np.int32)
    coarse0 = np.zeros((mbh, mbw, 2), np.int32)
    coarse1 = np.zeros((mbh, mbw, 2), np.int32)
    if not decode and kind != KIND_I:
        coarse0 = motion.coarse_field(cur_y, ref0, 16)
        if kind == KIND_B:
            coarse1 = motion.coarse_field(cur_y, ref1, 16)
    for mby in range(mbh):
        for mbx in range(mbw):
            y, x = 16 * mby, 16 * mbx
            if roi[mby, mbx]:
                mbt[mby, mbx] = ROI
                stats[ROI] += 1
                continue
            if not decode:
                best_j = 1e30
                try_intra = True
                if kind != KIND_I:
                    gy0, gx0 = 2 * mby, 2 * mbx
                    best_j = 1e30
                    # skip
                    info[0] = SKIP
                    cmv[:, :, :] = 0
                    info[1] = direct_vectors(kind, mvg, hasg, gy0, gx0, cmv)
                    direct_lists = info[1]
                    _inter_pred(
                        SKIP,
                        kind,
                        info,
                        y,
                        x,
                        cmv,
                        ref0,
                        ref0u,
                        ref0v,
                        ref1,
                        ref1u,
                        ref1v,
                        pl,
                        pu,
                        pv,
                        sc,
                        True,
                    )
                    best_j = _pred_ssd(cur_y, cur_u, cur_v, y, x, pl, pu, pv) + lam * skip_bias
                    best_info[:] = 0
                    best_info[0] = SKIP
                    best_info[1] = direct_lists
                    best_mv[:, :, :] = cmv
                    best_lv[:, :] = 0
                    skip_mv = cmv.copy()
                    # one vector per list
                    mvs16 = np.zeros((2, 2), np.int32)
                    costs16 = np.zeros(2, np.int64)
                    for lst in range(2 if kind == KIND_B else 1):
                        refp = ref0 if lst == 0 else ref1
                        py, px = mv_pred(mvg, hasg, lst, gy0, gx0, 2, gy0, gx0)
                        n = _candidates(mvg, hasg, lst, gy0, gx0, py, px, cands)
                        co = coarse0 if lst == 0 else coarse1
                        cands[n, 0], cands[n, 1] = co[mby, mbx, 0], co[mby, mbx, 1]
                        n += 1
                        my, mx, c = motion.search(
                            cur_y, refp, y, x, 16, 16, cands, n, py, px, lam_mv, sc
                        )
                        mvs16[lst, 0], mvs16[lst, 1], costs16[lst] = my, mx, c
                    # pass 1: each type's vectors and a SATD cost; pass 2: rate-distortion
                    # for the two cheapest only
                    types = (P16, P8, P16X8, P8X16, B_L0, B_L1, B_BI, B_DIRECT)
                    tmv = np.zeros((8, 2, 4, 2), np.int32)
                    tbits = np.zeros(8, np.int64)
                    pre = np.full(8, 1 << 60, np.int64)
                    for ti in range(8):
                        t = types[ti]
                        p_type = t == P16 or t == P8 or t == P16X8 or t == P8X16
                        if p_type != (kind == KIND_P):
                            continue
                        cmv[:, :, :] = 0
                        info[1] = direct_lists
                        if t == B_DIRECT:
                            cmv[:, :, :] = skip_mv
                        elif t == P8:
                            if costs16[0] < SPLIT_FROM:
                                continue  # a good single vector: four will not pay
                            for p in range(4):
                                oy, ox = 8 * (p // 2), 8 * (p % 2)
                                py, px = mv_pred(
                                    mvg, hasg, 0, gy0 + p // 2, gx0 + p % 2, 1, gy0, gx0
                                )
                                cands[0, 0], cands[0, 1] = mvs16[0, 0], mvs16[0, 1]
                                cands[1, 0], cands[1, 1] = py, px
                                my, mx, c = motion.search(
                                    cur_y, ref0, y + oy, x + ox, 8, 8, cands, 2, py, px, lam_mv, sc
                                )
                                cmv[0, p, 0], cmv[0, p, 1] = my, mx
                                # later partitions predict from this one
                                mvg[0, gy0 + p // 2, gx0 + p % 2, 0] = my
                                mvg[0, gy0 + p // 2, gx0 + p % 2, 1] = mx
                                hasg[0, gy0 + p // 2, gx0 + p % 2] = 1
                            for p in range(4):
                                hasg[0, gy0 + p // 2, gx0 + p % 2] = 0
                        elif t == P16X8 or t == P8X16:
                            if costs16[0] < SPLIT_FROM:
                                continue
                            for k in range(2):
                                gy, gx, w8, c0, c1 = _half(t, k, gy0, gx0)
                                oy, ox = 8 * (c0 // 2), 8 * (c0 % 2)
                                bh, bw = (8, 16) if t == P16X8 else (16, 8)
                                py, px = mv_pred(mvg, hasg, 0, gy, gx, w8, gy0, gx0)
                                cands[0, 0], cands[0, 1] = mvs16[0, 0], mvs16[0, 1]
                                cands[1, 0], cands[1, 1] = py, px
                                my, mx, c = motion.search(
                                    cur_y,
                                    ref0,
                                    y + oy,
                                    x + ox,
                                    bh,
                                    bw,
                                    cands,
                                    2,
                                    py,
                                    px,
                                    lam_mv,
                                    sc,
                                )
                                for cc in (c0, c1):
                                    cmv[0, cc, 0], cmv[0, cc, 1] = my, mx
                                    mvg[0, gy0 + cc // 2, gx0 + cc % 2, 0] = my
                                    mvg[0, gy0 + cc // 2, gx0 + cc % 2, 1] = mx
                                    hasg[0, gy0 + cc // 2, gx0 + cc % 2] = 1
                            for p in range(4):
                                hasg[0, gy0 + p // 2, gx0 + p % 2] = 0
                        else:
                            for lst in range(2):
                                if (lst == 0 and t == B_L1) or (
                                    lst == 1 and (t == P16 or t == B_L0)
                                ):
                                    continue
                                for p in range(4):
                                    cmv[lst, p, 0], cmv[lst, p, 1] = mvs16[lst, 0], mvs16[lst, 1]
                        mvb = 0
                        for lst in range(2):
                            if (lst == 0 and t == B_L1) or (lst == 1 and t != B_L1 and t != B_BI):
                                continue
                            if t == B_DIRECT:
                                break
                            for p in range(4):
                                if t == P8X16 and p > 1 or t == P16X8 and p % 2 == 1:
                                    continue  # the second cell of a partition: the same vector
                                if t != P8 and t != P16X8 and t != P8X16 and p > 0:
                                    break
                                mvb += 16 * (
                                    motion.mv_bits(cmv[lst, p, 0] - skip_mv[lst, 0, 0])
                                    + motion.mv_bits(cmv[lst, p, 1] - skip_mv[lst, 0, 1])
                                )
                        _inter_pred(
                            t,
                            kind,
                            info,
                            y,
                            x,
                            cmv,
                            ref0,
                            ref0u,
                            ref0v,
                            ref1,
                            ref1u,
                            ref1v,
                            pl,
                            pu,
                            pv,
                            sc,
                            False,
                        )
                        tmv[ti] = cmv
                        tbits[ti] = mvb
                        pre[ti] = motion.satd_block(cur_y, y, x, pl, 0, 0, 16, 16) + (
                            lam_mv * mvb >> 8
                        )
                    order = np.argsort(pre)
                    for oi in range(2):
                        ti = order[oi]
                        if pre[ti] >= 1 << 60:
                            break
                        t = types[ti]
                        cmv[:, :, :] = tmv[ti]
                        info[1] = direct_lists
                        _inter_pred(
                            t,
                            kind,
                            info,
                            y,
                            x,
                            cmv,
                            ref0,
                            ref0u,
                            ref0v,
                            ref1,
                            ref1u,
                            ref1v,
                            pl,
                            pu,
                            pv,
                            sc,
                            True,
                        )
                        bits = _inter_levels(
                            cur_y, cur_u, cur_v, mby, mbx, pl, pu, pv, qp, qpc, lv, info, model
                        )
                        bits += tbits[ti]
                        ssd = _recon_ssd(cur_y, cur_u, cur_v, y, x, pl, pu, pv, lv, qp, qpc)
                        j = ssd + lam * bits / 16.0
                        if j < best_j:
                            best_j = j
                            best_info[:] = info
                            best_info[0] = t
                            best_mv[:, :, :] = cmv
                            best_lv[:, :] = lv
                    # skip-like result: same vector as skip and nothing coded
                    if best_info[0] == P16 and best_info[2] == 0 and best_info[3] == 0:
                        if (
                            best_mv[0, 0, 0] == skip_mv[0, 0, 0]
                            and best_mv[0, 0, 1] == skip_mv[0, 0, 1]
                        ):
                            best_info[0] = SKIP
                    # intra, when prediction is poor
                    try_intra = best_j > lam * 40.0
                    if try_intra:  # a quick look first: the best 16x16 intra prediction's SATD
                        sa16 = 1 << 60
                        for m in range(4):
                            if intra.allowed16(m, y > 0, x > 0):
                                intra.predict16(rec_y, y, x, m, y > 0, x > 0, sc)
                                sa16 = min(sa16, motion.satd_block(cur_y, y, x, sc, 0, 0, 16, 16))
                        try_intra = sa16 < INTRA_LOOK * pre[order[0]]
                if try_intra:
                    ji = _decide_intra(
                        kind,
                        dcp,
                        cur_y,
                        cur_u,
                        cur_v,
                        rec_y,
                        rec_u,
                        rec_v,
                        mby,
                        mbx,
                        imode,
                        qp,
                        qpc,
                        dcq,
                        dcu,
                        dcv,
                        unit,
                        unitc,
                        lam,
                        info,
                        modes,
                        lv,
                        pred,
                        model,
                    )
                    if kind == KIND_I or ji + lam * intra_bias < best_j:
                        best_info[:] = info
                        best_lv[:, :] = lv
                info[:] = best_info
                mv[:, :, :] = best_mv
                lv[:, :] = best_lv
                t = info[0]
                if t != SKIP and t != INTRA and t != I16:
                    _inter_pred(
                        t,
                        kind,
                        info,
                        y,
                        x,
                        mv,
                        ref0,
                        ref0u,
                        ref0v,
                        ref1,
                        ref1u,
                        ref1v,
                        pl,
                        pu,
                        pv,
                        sc,
                        True,
                    )
                    _trim_levels(
                        cur_y, cur_u, cur_v, y, x, pl, pu, pv, lv, qp, qpc, lam, model, info
                    )
            syntax_mb(
                kind,
                dcp,
                decode,
                st,
                buf,
                model,
                mby,
                mbx,
                mbt,
                cbpg,
                cbpcg,
                imode,
                nzl,
                nzc,
                mvg,
                hasg,
                info,
                modes,
                mv,
                lv,
            )
            if decode and st[3] > OVERRUN_SLACK:
                return  # ran off the payload (or a value out of range): refused, stop here
            reconstruct_mb(
                kind,
                dcp,
                mby,
                mbx,
                info,
                modes,
                mv,
                lv,
                nzl,
                nzc,
                rec_y,
                rec_u,
                rec_v,
                ref0,
                ref0u,
                ref0v,
                ref1,
                ref1u,
                ref1v,
                qp,
                qpc,
                dcq,
                dcu,
                dcv,
                unit,
                unitc,
                pred,
            )
            stats[info[0]] += 1
