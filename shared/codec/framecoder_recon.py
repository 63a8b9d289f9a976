# mypy: disable-error-code="assignment, no-any-return, arg-type"
# (numba kernels: numpy scalars flow into int variables; as pyproject.toml overrides for framecoder)
"""The seed's lossy coder, one macroblock's reconstruction (:mod:`shared.codec.framecoder`'s
second section): the routine the decoder runs and the encoder runs too, so the encoder's
reconstruction is the decoder's by construction; compiled with numba."""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec import intra, motion
from shared.codec.framecoder_syntax import (
    B_BI,
    B_DIRECT,
    B_L0,
    B_L1,
    I16,
    INTRA,
    P8,
    P8X16,
    P16,
    P16X8,
    SKIP,
    DcLevels,
    Yuv,
)
from shared.codec.transform import dequantise, inverse


@numba.njit(cache=True, inline="always")
def avail4(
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
def add_block(  # pragma: no cover - compiled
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
    rec: Yuv,
    ref0: Yuv,
    ref1: Yuv,
    qp: int,
    qpc: int,
    dc: DcLevels,
    unit: int,
    unitc: int,
    pred: NDArray[np.int32],
) -> None:
    """Rebuild one macroblock from its syntax (the decoder's routine; the encoder runs it
    too). ``pred`` is (16, 16) scratch; ``dc`` the I picture's DC levels."""
    rec_y, rec_u, rec_v = rec
    ref0y, ref0u, ref0v = ref0
    ref1y, ref1u, ref1v = ref1
    dcq, dcu, dcv = dc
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
            add_block(rec_y, y + 4 * by, x + 4 * bx, pred, 4 * by, 4 * bx, r, True)
    if t == INTRA:
        for b in range(16):
            by, bx = b // 4, b % 4
            top, left, tr = avail4(y, x, by, bx, width)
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
                add_block(rc, cy + 4 * by, cx + 4 * bx, pred, 4 * by, 4 * bx, r, True)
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
                ref0y, y + oy, x + ox, mv[0, p, 0], mv[0, p, 1], size, size, pred, oy, ox
            )
        if use1:
            dst = scratch if use0 else pred
            motion.luma_pred(
                ref1y, y + oy, x + ox, mv[1, p, 0], mv[1, p, 1], size, size, dst, oy, ox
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
        add_block(rec_y, y + 4 * by, x + 4 * bx, pred, 4 * by, 4 * bx, r, coded)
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
            add_block(rc, cy + 4 * by, cx + 4 * bx, pred, 4 * by, 4 * bx, r, coded)
