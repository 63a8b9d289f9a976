# mypy: disable-error-code="assignment, no-any-return, arg-type"
# (numba kernels: numpy scalars flow into int variables; as pyproject.toml overrides for framecoder)
"""The seed's lossy coder, one macroblock's syntax (:mod:`shared.codec.framecoder`'s first
section): macroblock kinds and types, the adaptive contexts, the per-picture grids both sides
keep, H.264's vector prediction and the coding (or parsing) of a macroblock's decisions,
vectors and levels, compiled with numba."""

from __future__ import annotations

from typing import NamedTuple

import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec import dcplane, intra, residual
from shared.codec.residual import code_block
from shared.codec.symbols import bit, signed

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


class Grids(NamedTuple):
    """Per-picture state both sides keep: macroblock types, intra modes, coded flags,
    vectors (arrays only: the kernels take it as one argument). :meth:`new` makes them."""

    mbt: NDArray[np.int32]  # (H/16, W/16) macroblock type, -1 before coding
    cbp: NDArray[np.uint8]  # (H/8, W/8) luma coded-block bits
    cbpc: NDArray[np.uint8]  # (H/16, W/16) chroma coded-block bit
    imode: NDArray[np.int32]  # (H/4, W/4) intra 4x4 modes, -1 where none
    nzl: NDArray[np.uint8]  # (H/4, W/4) luma blocks with levels
    nzc: NDArray[np.uint8]  # (2, H/8, W/8) chroma blocks with levels
    mvg: NDArray[np.int32]  # (2, H/8, W/8, 2) vectors per list on the 8x8 grid
    hasg: NDArray[np.uint8]  # (2, H/8, W/8) where ``mvg`` holds a vector

    @classmethod
    def new(cls, height: int, width: int) -> Grids:
        mbh, mbw = height // 16, width // 16
        return cls(
            np.full((mbh, mbw), -1, np.int32),
            np.zeros((2 * mbh, 2 * mbw), np.uint8),
            np.zeros((mbh, mbw), np.uint8),
            np.full((4 * mbh, 4 * mbw), -1, np.int32),
            np.zeros((4 * mbh, 4 * mbw), np.uint8),
            np.zeros((2, 2 * mbh, 2 * mbw), np.uint8),
            np.zeros((2, 2 * mbh, 2 * mbw, 2), np.int32),
            np.zeros((2, 2 * mbh, 2 * mbw), np.uint8),
        )


class Yuv(NamedTuple):
    """A picture's three planes as one kernel argument: the current picture, the
    reconstruction, or a reference (whose luma is the (4, H + 2 PAD, W + 2 PAD) half-sample
    planes of :func:`shared.codec.motion.half_planes`, chroma padded)."""

    y: NDArray[np.uint8]
    u: NDArray[np.uint8]
    v: NDArray[np.uint8]


class DcLevels(NamedTuple):
    """An I picture's DC planes (one value per 4x4 block), luma and chroma."""

    y: NDArray[np.int32]
    u: NDArray[np.int32]
    v: NDArray[np.int32]


class RangeState(NamedTuple):
    """The range coder's state, its byte buffer and the adaptive model
    (:mod:`shared.codec.rangecoder`)."""

    st: NDArray[np.int64]
    buf: NDArray[np.uint8]
    model: NDArray[np.int32]


class PictureParams(NamedTuple):
    """One picture's coding parameters (the scalars :func:`~shared.codec.framecoder.
    code_picture` takes). ``dcp``: the DC levels are coded as DC planes (wavelet, detail bands
    at step ``dcstep``, the geometries ``geo_l`` / ``geo_c``); ``unit`` / ``unitc``: the DC
    units, luma and chroma; ``lam``: the Lagrangian; ``skip_bias`` / ``intra_bias``: added to
    skip's and intra's costs, in units of ``lam``."""

    qp: int
    qpc: int
    dcp: bool
    dcstep: int
    geo_l: NDArray[np.int64]
    geo_c: NDArray[np.int64]
    lam: float
    skip_bias: float
    intra_bias: float
    unit: int
    unitc: int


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
def half_partition(
    t: int, k: int, gy0: int, gx0: int
) -> tuple[int, int, int, int, int]:  # pragma: no cover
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
    coder: RangeState,
    mby: int,
    mbx: int,
    grids: Grids,
    info: NDArray[np.int32],
    modes: NDArray[np.int32],
    mv: NDArray[np.int32],
    lv: NDArray[np.int32],
) -> None:
    """Code (or parse) one macroblock's syntax; updates the grids. See the module."""
    st, buf, model = coder
    mbt, cbpg, cbpcg, imode, nzl, nzc, mvg, hasg = grids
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
            gy, gx, w8, c0, c1 = half_partition(t, k, gy0, gx0)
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
