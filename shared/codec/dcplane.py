"""The seed's DC plane: a 5/3 lifting wavelet with zerotree coding (section 4).

In I frames the DC (corner) coefficient of every 4x4 block is not coded in the block: the
blocks' quantised DC levels form a plane (1/16 of the samples), transformed by the
reversible integer 5/3 wavelet (JPEG 2000's lifting, whole-sample symmetric extension) and
coded as zerotrees: coarse to fine, a zero coefficient whose descendants are all zero is
one "zerotree root" decision and its descendants cost nothing; every decision is an
adaptive binary event whose context holds the band, the level, whether the parent and the
coded neighbours are significant (the seed's conditional arithmetic coding).

The quantisation (one step per QP, before the wavelet) makes the DC plane exact on both
sides, so intra prediction of the blocks can use it.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec.symbols import bit, bypass, signed, ueg

MAX_LEVELS = 4
# Context layout.
_LL = 0  # signed(): 1 + 8 contexts, x 3 energy classes
_SIG = 32  # [level 0..3][orient 0..2][parent sig 0..1][neighbours 0..2]
_ZTR = _SIG + 4 * 3 * 2 * 3  # [level][orient][parent]
_MAG = _ZTR + 4 * 3 * 2  # [level][8]
N_CONTEXTS = _MAG + 4 * 8 + 8


def geometry(h: int, w: int) -> NDArray[np.int64]:
    """(levels + 1, 2) sizes of the low band after 0, 1, ... levels of the wavelet."""
    sizes = [(h, w)]
    while len(sizes) <= MAX_LEVELS and min(sizes[-1]) >= 8:
        hh, ww = sizes[-1]
        sizes.append(((hh + 1) // 2, (ww + 1) // 2))
    return np.array(sizes, np.int64)


@numba.njit(cache=True)
def _lift(
    x: NDArray[np.int32], n: int, tmp: NDArray[np.int32], inverse: bool
) -> None:  # pragma: no cover
    """1-D reversible 5/3 of ``x[:n]``: low half first, then high (in place)."""
    if n < 2:
        return
    nl, nh = (n + 1) // 2, n // 2
    if not inverse:
        for i in range(nh):
            right = x[2 * i + 2] if 2 * i + 2 < n else x[2 * i]
            tmp[nl + i] = x[2 * i + 1] - ((x[2 * i] + right) >> 1)
        for i in range(nl):
            dl = tmp[nl + i - 1] if i >= 1 else tmp[nl]
            dr = tmp[nl + i] if i < nh else tmp[nl + nh - 1]
            tmp[i] = x[2 * i] + ((dl + dr + 2) >> 2)
        for i in range(n):
            x[i] = tmp[i]
    else:
        for i in range(nl):
            dl = x[nl + i - 1] if i >= 1 else x[nl]
            dr = x[nl + i] if i < nh else x[nl + nh - 1]
            tmp[2 * i] = x[i] - ((dl + dr + 2) >> 2)
        for i in range(nh):
            right = tmp[2 * i + 2] if 2 * i + 2 < n else tmp[2 * i]
            tmp[2 * i + 1] = x[nl + i] + ((tmp[2 * i] + right) >> 1)
        for i in range(n):
            x[i] = tmp[i]


@numba.njit(cache=True)
def wavelet(
    plane: NDArray[np.int32], geo: NDArray[np.int64], inverse: bool
) -> None:  # pragma: no cover
    """Forward (Mallat layout, in place) or inverse 2-D 5/3 over the levels of ``geo``."""
    levels = geo.shape[0] - 1
    n = max(plane.shape[0], plane.shape[1])
    line = np.empty(n, np.int32)
    tmp = np.empty(n, np.int32)
    for step in range(levels):
        lv = levels - 1 - step if inverse else step
        h, w = geo[lv, 0], geo[lv, 1]
        if not inverse:
            for y in range(h):
                for x in range(w):
                    line[x] = plane[y, x]
                _lift(line, w, tmp, False)
                for x in range(w):
                    plane[y, x] = line[x]
        for x in range(w):
            for y in range(h):
                line[y] = plane[y, x]
            _lift(line, h, tmp, inverse)
            for y in range(h):
                plane[y, x] = line[y]
        if inverse:
            for y in range(h):
                for x in range(w):
                    line[x] = plane[y, x]
                _lift(line, w, tmp, True)
                for x in range(w):
                    plane[y, x] = line[x]


@numba.njit(cache=True, inline="always")
def _band(geo: NDArray[np.int64], lv: int, o: int) -> tuple[int, int, int, int]:  # pragma: no cover
    """(row0, col0, rows, cols) of orientation ``o`` (0 HL, 1 LH, 2 HH) at level ``lv``."""
    hl, wl, hp, wp = geo[lv, 0], geo[lv, 1], geo[lv - 1, 0], geo[lv - 1, 1]
    if o == 0:
        return 0, wl, hl, wp - wl
    if o == 1:
        return hl, 0, hp - hl, wl
    return hl, wl, hp - hl, wp - wl


@numba.njit(cache=True)
def _descendants_zero(
    c: NDArray[np.int32], geo: NDArray[np.int64], dz: NDArray[np.uint8]
) -> None:  # pragma: no cover
    """dz[y, x] = 1 where every descendant of the coefficient is zero (encoder side)."""
    levels = geo.shape[0] - 1
    dz[:, :] = 1
    for lv in range(2, levels + 1):
        for o in range(3):
            r0, c0, nr, nc = _band(geo, lv, o)
            s0, t0, mr, mc = _band(geo, lv - 1, o)
            for y in range(nr):
                for x in range(nc):
                    z = 1
                    for a in range(2):
                        for b in range(2):
                            cy, cx = 2 * y + a, 2 * x + b
                            if cy < mr and cx < mc:
                                if c[s0 + cy, t0 + cx] != 0 or dz[s0 + cy, t0 + cx] == 0:
                                    z = 0
                    dz[r0 + y, c0 + x] = z


@numba.njit(cache=True)
def code(  # pragma: no cover - compiled
    c: NDArray[np.int32],
    geo: NDArray[np.int64],
    decode: bool,
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
) -> None:
    """Code the wavelet coefficients ``c`` (Mallat layout) as zerotrees (or decode into ``c``)."""
    levels = geo.shape[0] - 1
    h0, w0 = c.shape
    dz = np.ones((h0, w0), np.uint8)
    if not decode:
        _descendants_zero(c, geo, dz)
    else:
        c[:, :] = 0
    inside = np.zeros((h0, w0), np.uint8)  # 1: a zerotree's descendant, known zero
    hl, wl = geo[levels, 0], geo[levels, 1]
    for y in range(hl):
        for x in range(wl):
            wv = c[y, x - 1] if x else (c[y - 1, x] if y else 0)
            nv = c[y - 1, x] if y else wv
            nw = c[y - 1, x - 1] if (x and y) else nv
            if nw >= max(wv, nv):
                p = min(wv, nv)
            elif nw <= min(wv, nv):
                p = max(wv, nv)
            else:
                p = wv + nv - nw
            act = abs(wv - nw) + abs(nv - nw)
            e = 0 if act < 4 else (1 if act < 32 else 2)
            r = signed(st, buf, model, _LL + 10 * e, 9, 16, c[y, x] - p, decode)
            c[y, x] = p + r
    for lv in range(levels, 0, -1):
        li = min(lv - 1, 3)
        for o in range(3):
            r0, c0, nr, nc = _band(geo, lv, o)
            s0, t0, mr, mc = _band(geo, lv - 1, o) if lv > 1 else (0, 0, 0, 0)
            p0, q0, pr, pc = _band(geo, lv + 1, o) if lv < levels else (0, 0, 0, 0)
            for y in range(nr):
                for x in range(nc):
                    yy, xx = r0 + y, c0 + x
                    has_children = lv > 1 and 2 * y < mr and 2 * x < mc
                    if inside[yy, xx]:
                        if has_children:
                            for a in range(2):
                                for b in range(2):
                                    if 2 * y + a < mr and 2 * x + b < mc:
                                        inside[s0 + 2 * y + a, t0 + 2 * x + b] = 1
                        continue
                    par = 0
                    if lv < levels and y // 2 < pr and x // 2 < pc:
                        par = 1 if c[p0 + y // 2, q0 + x // 2] != 0 else 0
                    nbr = 0
                    if x and c[yy, xx - 1] != 0:
                        nbr += 1
                    if y and c[yy - 1, xx] != 0:
                        nbr += 1
                    ctx = _SIG + ((li * 3 + o) * 2 + par) * 3 + nbr
                    v = c[yy, xx]
                    sig = bit(st, buf, model, ctx, 1 if v != 0 else 0, decode)
                    if not sig:
                        if has_children:
                            ztr = bit(
                                st,
                                buf,
                                model,
                                _ZTR + (li * 3 + o) * 2 + par,
                                int(dz[yy, xx]),
                                decode,
                            )
                            if ztr:
                                for a in range(2):
                                    for b in range(2):
                                        if 2 * y + a < mr and 2 * x + b < mc:
                                            inside[s0 + 2 * y + a, t0 + 2 * x + b] = 1
                        continue
                    m = ueg(st, buf, model, _MAG + li * 8, 8, 14, abs(v) - 1, decode) + 1
                    s = bypass(st, buf, 1 if v < 0 else 0, decode)
                    c[yy, xx] = -m if s else m
