"""Entropy coding of a 4x4 block's quantised levels (CABAC's binarisation, our range coder).

A block is: a coded-block flag (context: how many of the left and upper blocks are coded),
then the significance map in zig-zag order (a "significant" and a "last" flag per
position, each with its own context), then the levels from the last back to the first:
"greater than one" under CABAC's context of how many ones and larger levels came before,
the rest in unary (context: how many larger levels before) with an Exp-Golomb escape, the
sign as a bypass bit. Four categories keep separate statistics: luma AC of I frames (the DC
is in the DC plane), luma of P/B frames, and the same two for chroma.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec.symbols import bit, bypass, ueg
from shared.codec.transform import ZIGZAG

CAT_LUMA_AC, CAT_LUMA, CAT_CHROMA_AC, CAT_CHROMA = range(4)
CBF = 0
SIG = CBF + 4 * 3
LAST = SIG + 4 * 16
GT1 = LAST + 4 * 16
ABS = GT1 + 4 * 5
N_CONTEXTS = ABS + 4 * 5
#: A level above this marks a corrupt stream (H.264 levels stay far below it).
MAX_LEVEL = 1 << 16


@numba.njit(cache=True)
def code_block(  # pragma: no cover - compiled
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    base: int,
    cat: int,
    nb: int,
    z: NDArray[np.int32],
    start: int,
    decode: bool,
) -> int:
    """Code the levels ``z`` (16, raster) from scan position ``start``; returns 1 if coded.

    ``base`` is the offset of this coder's contexts in ``model``; ``nb`` (0..2) how many
    neighbouring blocks are coded.
    """
    last = -1
    if not decode:
        for i in range(start, 16):
            if z[ZIGZAG[i]] != 0:
                last = i
    cbf = bit(st, buf, model, base + CBF + cat * 3 + nb, 1 if last >= 0 else 0, decode)
    if decode:
        for i in range(16):
            z[i] = 0
    if not cbf:
        return 0
    pos = np.empty(16, np.int64)
    n = 0
    ended = False
    for i in range(start, 15):
        s = bit(st, buf, model, base + SIG + cat * 16 + i, 1 if z[ZIGZAG[i]] != 0 else 0, decode)
        if s:
            pos[n] = i
            n += 1
            if bit(st, buf, model, base + LAST + cat * 16 + i, 1 if i == last else 0, decode):
                ended = True
                break
    if not ended:
        pos[n] = 15
        n += 1
    gt1, eq1 = 0, 0
    for k in range(n - 1, -1, -1):
        r = ZIGZAG[pos[k]]
        a = abs(z[r])
        c1 = 0 if gt1 else min(4, 1 + eq1)
        g = bit(st, buf, model, base + GT1 + cat * 5 + c1, 1 if a > 1 else 0, decode)
        if g:
            a = 2 + ueg(st, buf, model, base + ABS + cat * 5 + min(4, gt1), 1, 13, a - 2, decode)
            gt1 += 1
            if a > MAX_LEVEL:
                st[3] += 1 << 20
                a = MAX_LEVEL
        else:
            a = 1
            eq1 += 1
        s = bypass(st, buf, 1 if z[r] < 0 else 0, decode)
        if decode:
            z[r] = -a if s else a
    return 1


#: -log2(p / 4096) in 1/16 bits for each 12-bit probability (the encoder's rate estimates).
COST = np.array([0] + [round(-16 * np.log2(p / 4096)) for p in range(1, 4096)] + [0], np.int64)


@numba.njit(cache=True, inline="always")
def _bin_cost(model: NDArray[np.int32], ctx: int, b: int) -> int:  # pragma: no cover
    p = model[ctx] & 0xFFFF
    return COST[p] if b == 0 else COST[4096 - p]


@numba.njit(cache=True)
def block_cost(  # pragma: no cover - compiled
    model: NDArray[np.int32], base: int, cat: int, nb: int, z: NDArray[np.int32], start: int
) -> int:
    """The bits (1/16) :func:`code_block` would spend on ``z`` with the model as it is now."""
    last = -1
    for i in range(start, 16):
        if z[ZIGZAG[i]] != 0:
            last = i
    if last < 0:
        return _bin_cost(model, base + CBF + cat * 3 + nb, 0)
    bits = _bin_cost(model, base + CBF + cat * 3 + nb, 1)
    for i in range(start, min(last + 1, 15)):
        s = 1 if z[ZIGZAG[i]] != 0 else 0
        bits += _bin_cost(model, base + SIG + cat * 16 + i, s)
        if s:
            bits += _bin_cost(model, base + LAST + cat * 16 + i, 1 if i == last else 0)
    gt1, eq1 = 0, 0
    for i in range(last, start - 1, -1):
        a = abs(z[ZIGZAG[i]])
        if a == 0:
            continue
        c1 = 0 if gt1 else min(4, 1 + eq1)
        bits += 16  # sign
        if a > 1:
            bits += _bin_cost(model, base + GT1 + cat * 5 + c1, 1)
            ctx = base + ABS + cat * 5 + min(4, gt1)
            rest = a - 2
            for _ in range(min(rest, 13)):
                bits += _bin_cost(model, ctx, 1)
            if rest < 13:
                bits += _bin_cost(model, ctx, 0)
            else:
                e = rest - 13 + 1
                n = 0
                while e > 1:
                    e >>= 1
                    n += 1
                bits += 16 * (2 * n + 1)
            gt1 += 1
        else:
            bits += _bin_cost(model, base + GT1 + cat * 5 + c1, 0)
            eq1 += 1
    return bits
