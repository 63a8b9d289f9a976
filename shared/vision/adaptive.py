"""The default de-interlacer: bwdif's motion test with a Lanczos-4 intra interpolator.

For each missing row of field ``t`` the interpolator looks at five fields: ``t-2, t, t+2``
(the same parity as the output field) and ``t-1, t+1`` (the other parity, which hold the
missing rows themselves, captured 1/60 s earlier and later). Per pixel, with ``c`` and ``e``
the field pixels above and below:

1. Temporal prediction ``d = (P + N) >> 1`` from the other-parity fields, and the motion
   measure ``diff = max(|P - N| / 2, change of (c, e) since t-2, change until t+2)``, widened
   by the vertical check of yadif/bwdif. ``diff == 0`` means static: ``d`` is the answer.
2. Otherwise a spatial prediction: where the vertical edge ``|c - e|`` is stronger than the
   temporal change, bwdif's blend of a low-pass intra filter and the temporal high band;
   elsewhere the 8-tap Lanczos-4 kernel on the current field (the windowed version of the
   seed's truncated sinc, eq. 6: it keeps the pass band the seed's kernel ripples).
3. The prediction is clipped to ``[d - diff, d + diff]``, so it may move away from the
   temporal value only as far as the local motion allows.

The formula is integer arithmetic (taps scaled by 2^13), evaluated exactly (in float32 on
integers below 2^24, see :func:`_row`), so the output is the same on every machine.
Measured against FFmpeg's ``bwdif`` in ``telemed bench deinterlace``.

The loops are compiled with numba (one pass per pixel; a per-pixel Python loop would be
~1000x slower); the first call in a process compiles them (cached on disk afterwards). The
row loop has no branch: both spatial predictions and the clip are computed for every pixel
and selected, in float32 (8 lanes of AVX2; numba widens int32 arithmetic to int64), with
no NaN handling in min/max, so LLVM vectorises it; the rows it reads are whole-frame rows
of unit stride. Away from the top and bottom edge two neighbouring output rows are computed
in one pass (:func:`_rows2`), so each input pixel is loaded and converted to float32 once for
both (27 conversions per two rows instead of 44; 0.88 -> 0.72 ms per 1080p field on Zen 5),
and the field's own rows are copied into the output frame beside them. The branching int
loop it replaced ran at ~0.1-0.2x bwdif on an AVX2 EPYC; the output is bit-identical
(tested against the per-pixel reference).
"""

from __future__ import annotations

import functools
from typing import Any

import numba
import numpy as np
from numpy.typing import NDArray

#: Lanczos-4 at the eight half-integer offsets -3.5 .. 3.5, scaled to sum 2^13.
_X = np.arange(8) - 3.5
_LANCZOS = np.sinc(_X) * np.sinc(_X / 4.0)
LANCZOS4_TAPS = np.rint(_LANCZOS / _LANCZOS.sum() * 8192).astype(np.int32)
LANCZOS4_TAPS[3] = LANCZOS4_TAPS[4] = (8192 - int(LANCZOS4_TAPS.sum()) + 2 * LANCZOS4_TAPS[3]) // 2

# bwdif's coefficients (libavfilter/bwdif.c), all /8192: intra low-pass, temporal high band,
# and the plain intra filter it uses when the vertical edge is weak.
_LF0, _LF1 = 4309, 213
_HF0, _HF1, _HF2 = 5570, 3801, 1016


def mirror_index(index: NDArray[np.int64], n: int) -> NDArray[np.int64]:
    """Reflect row indices into ``0 .. n-1`` without repeating the edge row."""
    if n == 1:
        return np.zeros_like(index)
    period = 2 * (n - 1)
    index = np.abs(index) % period
    return np.where(index >= n, period - index, index)


_F = np.float32
_HALF = _F(0.5)
_INV_8192 = _F(1.0 / 8192)
_QUARTER = _F(0.25)


_FASTMATH = {"nnan", "ninf", "nsz", "contract"}


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH, inline="always")
def _pixel(  # noqa: PLR0913 - the 22 values one output pixel reads, the taps
    cm3: np.float32,
    cm2: np.float32,
    cm1: np.float32,
    c: np.float32,
    e: np.float32,
    c2: np.float32,
    c3: np.float32,
    c4: np.float32,
    pa: np.float32,
    pb: np.float32,
    na: np.float32,
    nb: np.float32,
    pm4: np.float32,
    pm2: np.float32,
    p: np.float32,
    pp2: np.float32,
    pp4: np.float32,
    nm4: np.float32,
    nm2: np.float32,
    n: np.float32,
    np2: np.float32,
    np4: np.float32,
    t0: np.float32,
    t1: np.float32,
    t2: np.float32,
    t3: np.float32,
) -> np.uint8:  # pragma: no cover - compiled; exercised through interpolate_missing
    """One output pixel from its 22 input pixels (integers, as float32), branch-free: every
    prediction is computed and the answer selected, so LLVM vectorises the loops around it.

    The integer formula is evaluated in float32, exactly: every intermediate is an integer
    below 2^24 in magnitude (the largest, bwdif's high band, stays under 2^23), and each
    right shift by k is a floor of a division by 2^k, also exact. float32, because numba
    widens int32 (and uint16) arithmetic to int64 (half the lanes; measured 1.3x slower);
    ``fastmath`` only as far as no NaN, no infinity and no signed zero (plain vminps/vmaxps)
    and contraction (a multiply and an add fused: exact too, every product and sum being an
    integer below 2^24; measured 2-3 % faster on Zen 3), never reassociation.
    """
    d = np.floor((p + n) * _HALF)
    td0 = abs(p - n)
    td1 = abs(pa - c) + abs(pb - e)
    td2 = abs(na - c) + abs(nb - e)
    # max(td0 >> 1, td1 >> 1, td2 >> 1) as one shift of the largest (floor is monotone)
    still = np.floor(max(td0, max(td1, td2)) * _HALF)  # 0: static, temporal value
    up = pm2 + nm2
    down = pp2 + np2
    b = np.floor(up * _HALF) - c
    f = np.floor(down * _HALF) - e
    hi = max(d - e, max(d - c, min(b, f)))
    lo = min(d - e, min(d - c, max(b, f)))
    diff = max(still, max(lo, -hi))
    far = pm4 + nm4 + pp4 + np4
    high = np.floor((_F(_HF0) * (p + n) - _F(_HF1) * (up + down) + _F(_HF2) * far) * _QUARTER)
    near = cm1 + c2
    edge = np.floor((high + _F(_LF0) * (c + e) - _F(_LF1) * near) * _INV_8192)
    acc = t0 * (c + e) + t1 * near + t2 * (cm2 + c3)
    lanczos = np.floor((acc + t3 * (cm3 + c4) + _F(4096)) * _INV_8192)
    value = edge if abs(c - e) > td0 else lanczos
    value = min(max(value, d - diff), d + diff)
    value = min(max(value, _F(0)), _F(255))
    return np.uint8(d if still == 0 else value)


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _row(  # noqa: PLR0913 - the 22 rows one output row reads, the taps, the output
    cm3: NDArray[np.uint8],
    cm2: NDArray[np.uint8],
    cm1: NDArray[np.uint8],
    c0: NDArray[np.uint8],
    c1: NDArray[np.uint8],
    c2: NDArray[np.uint8],
    c3: NDArray[np.uint8],
    c4: NDArray[np.uint8],
    pa: NDArray[np.uint8],
    pb: NDArray[np.uint8],
    na: NDArray[np.uint8],
    nb: NDArray[np.uint8],
    pm4: NDArray[np.uint8],
    pm2: NDArray[np.uint8],
    p0: NDArray[np.uint8],
    pp2: NDArray[np.uint8],
    pp4: NDArray[np.uint8],
    nm4: NDArray[np.uint8],
    nm2: NDArray[np.uint8],
    n0: NDArray[np.uint8],
    np2: NDArray[np.uint8],
    np4: NDArray[np.uint8],
    t0: np.float32,
    t1: np.float32,
    t2: np.float32,
    t3: np.float32,
    row: NDArray[np.uint8],
) -> None:  # pragma: no cover - compiled; exercised through interpolate_missing
    """One output row (:func:`_pixel` along it): the rows near the top and bottom edge,
    whose mirrored neighbours :func:`_rows2` cannot share."""
    for x in range(row.shape[0]):
        row[x] = _pixel(
            _F(cm3[x]), _F(cm2[x]), _F(cm1[x]), _F(c0[x]), _F(c1[x]), _F(c2[x]), _F(c3[x]),
            _F(c4[x]), _F(pa[x]), _F(pb[x]), _F(na[x]), _F(nb[x]),
            _F(pm4[x]), _F(pm2[x]), _F(p0[x]), _F(pp2[x]), _F(pp4[x]),
            _F(nm4[x]), _F(nm2[x]), _F(n0[x]), _F(np2[x]), _F(np4[x]), t0, t1, t2, t3,
        )  # fmt: skip


@numba.njit(cache=True, nogil=True, fastmath=_FASTMATH)
def _rows2(  # noqa: PLR0913 - the 27 rows two output rows read, the taps, the outputs
    c: tuple[NDArray[np.uint8], ...],
    pv2: tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]],
    nx2: tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]],
    pv1: tuple[NDArray[np.uint8], ...],
    nx1: tuple[NDArray[np.uint8], ...],
    t0: np.float32,
    t1: np.float32,
    t2: np.float32,
    t3: np.float32,
    row0: NDArray[np.uint8],
    row1: NDArray[np.uint8],
) -> None:  # pragma: no cover - compiled; exercised through interpolate_missing
    """Two neighbouring output rows in one pass: the second reads field rows 1 .. 8 where
    the first reads 0 .. 7 (and other-parity rows 1 .. 5 for 0 .. 4), so each input pixel
    is loaded and converted once for both: 27 conversions instead of 44."""
    c_0, c_1, c_2, c_3, c_4, c_5, c_6, c_7, c_8 = c
    for x in range(row0.shape[0]):
        f0, f1, f2, f3 = _F(c_0[x]), _F(c_1[x]), _F(c_2[x]), _F(c_3[x])
        f4, f5, f6, f7, f8 = _F(c_4[x]), _F(c_5[x]), _F(c_6[x]), _F(c_7[x]), _F(c_8[x])
        a0, a1, a2 = _F(pv2[0][x]), _F(pv2[1][x]), _F(pv2[2][x])
        b0, b1, b2 = _F(nx2[0][x]), _F(nx2[1][x]), _F(nx2[2][x])
        p0, p1, p2 = _F(pv1[0][x]), _F(pv1[1][x]), _F(pv1[2][x])
        p3, p4, p5 = _F(pv1[3][x]), _F(pv1[4][x]), _F(pv1[5][x])
        n0, n1, n2 = _F(nx1[0][x]), _F(nx1[1][x]), _F(nx1[2][x])
        n3, n4, n5 = _F(nx1[3][x]), _F(nx1[4][x]), _F(nx1[5][x])
        row0[x] = _pixel(
            f0, f1, f2, f3, f4, f5, f6, f7, a0, a1, b0, b1,
            p0, p1, p2, p3, p4, n0, n1, n2, n3, n4, t0, t1, t2, t3,
        )  # fmt: skip
        row1[x] = _pixel(
            f1, f2, f3, f4, f5, f6, f7, f8, a1, a2, b1, b2,
            p1, p2, p3, p4, p5, n1, n2, n3, n4, n5, t0, t1, t2, t3,
        )  # fmt: skip


@numba.njit(cache=True, nogil=True)
def _copy(src: NDArray[np.uint8], dst: NDArray[np.uint8]) -> None:  # pragma: no cover
    """``dst[:] = src`` as a plain loop, which LLVM vectorises (numba's slice assignment of
    a row measured 0.3 ms per 1080p field, as long as the rest of the kernel)."""
    for x in range(dst.shape[0]):
        dst[x] = src[x]


@numba.njit(cache=True, nogil=True)
def _kernel(  # noqa: PLR0913 - five frames, four index tables and the output
    prev2: NDArray[np.uint8],
    prev1: NDArray[np.uint8],
    cur: NDArray[np.uint8],
    next1: NDArray[np.uint8],
    next2: NDArray[np.uint8],
    cur_rows: NDArray[np.int64],
    other_rows: NDArray[np.int64],
    out_rows: NDArray[np.int64],
    keep_rows: NDArray[np.int64],
    shares: NDArray[np.bool_],
    taps: NDArray[np.int32],
    out: NDArray[np.uint8],
) -> None:  # pragma: no cover - compiled; exercised through interpolate_missing
    t0, t1, t2, t3 = _F(taps[3]), _F(taps[2]), _F(taps[1]), _F(taps[0])
    count = out_rows.shape[0]
    m = 0
    while m < count:
        r = cur_rows[m]
        o = other_rows[m]
        if m + 1 < count and shares[m]:  # rows m and m + 1 read shifted windows: one pass
            r1 = cur_rows[m + 1]
            o1 = other_rows[m + 1]
            _rows2((cur[r[0]], cur[r[1]], cur[r[2]], cur[r[3]], cur[r[4]], cur[r[5]],
                    cur[r[6]], cur[r[7]], cur[r1[7]]),
                   (prev2[r[3]], prev2[r[4]], prev2[r1[4]]),
                   (next2[r[3]], next2[r[4]], next2[r1[4]]),
                   (prev1[o[0]], prev1[o[1]], prev1[o[2]], prev1[o[3]], prev1[o[4]],
                    prev1[o1[4]]),
                   (next1[o[0]], next1[o[1]], next1[o[2]], next1[o[3]], next1[o[4]],
                    next1[o1[4]]),
                   t0, t1, t2, t3, out[out_rows[m]], out[out_rows[m + 1]])  # fmt: skip
            step = 2
        else:
            _row(cur[r[0]], cur[r[1]], cur[r[2]], cur[r[3]], cur[r[4]], cur[r[5]], cur[r[6]],
                 cur[r[7]], prev2[r[3]], prev2[r[4]], next2[r[3]], next2[r[4]],
                 prev1[o[0]], prev1[o[1]], prev1[o[2]], prev1[o[3]], prev1[o[4]],
                 next1[o[0]], next1[o[1]], next1[o[2]], next1[o[3]], next1[o[4]],
                 t0, t1, t2, t3, out[out_rows[m]])  # fmt: skip
            step = 1
        for k in range(m, min(m + step, keep_rows.shape[0])):  # kept rows, while in cache
            _copy(cur[keep_rows[k]], out[keep_rows[k]])
        m += step
    for k in range(count, keep_rows.shape[0]):
        _copy(cur[keep_rows[k]], out[keep_rows[k]])


@functools.lru_cache(maxsize=16)
def _tables(height: int, parity: int) -> tuple[NDArray[Any], ...]:
    """The row tables of one frame height and parity: the eight field rows and five
    other-parity rows each missing row reads, the missing rows and the kept rows (read-only,
    shared by every call)."""
    n_cur = len(range(parity, height, 2))
    count = len(range(1 - parity, height, 2))
    m = np.arange(count, dtype=np.int64)
    # Missing row m lies between field rows m - parity and m - parity + 1; field row k of
    # parity q is frame row 2 k + q.
    cur_rows = 2 * mirror_index((m - parity)[:, None] + np.arange(-3, 5), n_cur) + parity
    other = 1 - parity
    other_rows = 2 * mirror_index(m[:, None] + np.arange(-2, 3), count) + other
    keep_rows = np.arange(parity, height, 2, dtype=np.int64)
    # shares[m]: missing row m + 1 reads the windows of row m shifted by one row (away from
    # the mirrored edges), so the two can be computed in one pass (_rows2).
    shares = np.zeros(count, dtype=np.bool_)
    shares[:-1] = np.all(cur_rows[1:, :7] == cur_rows[:-1, 1:], axis=1) & np.all(
        other_rows[1:, :4] == other_rows[:-1, 1:], axis=1
    )
    tables = (cur_rows, other_rows, 2 * m + other, keep_rows, shares)
    for table in tables:
        table.flags.writeable = False
    return tables


def interpolate_missing(
    frames: tuple[Any, Any, Any, Any, Any],
    parity: int,
    out: NDArray[np.uint8],
    keep: bool = False,
) -> None:
    """Fill the missing rows of the middle frame's field into ``out``.

    Parameters
    ----------
    frames : five (H, W) uint8 arrays
        The frames holding fields ``t-2, t-1, t, t+1, t+2``: fields ``t-2, t, t+2`` are the
        rows of parity ``parity`` of the first, third and fifth frame, ``t-1`` and ``t+1``
        the other parity's rows of the second and fourth. Whole frames, not field views:
        the rows the kernel reads then have unit stride, which its vectorised loop needs.
    parity : {0, 1}
        0 when field ``t`` is the top field (even frame rows).
    out : (H, W) uint8 array, C-contiguous
        Its rows ``1 - parity, 3 - parity, ...`` (the missing rows) are written; the
        others are left as they are, unless ``keep``.
    keep : bool
        Also copy field ``t``'s own rows (``parity, parity + 2, ...`` of the third frame)
        into ``out``, each beside the missing row the kernel has just written: ``out`` is
        then the whole progressive frame.
    """
    planes = tuple(np.ascontiguousarray(f) for f in frames)  # no copy for whole planes
    cur_rows, other_rows, out_rows, keep_rows, shares = _tables(planes[2].shape[0], parity)
    prev2, prev1, cur, next1, next2 = planes
    _kernel(
        prev2,
        prev1,
        cur,
        next1,
        next2,
        cur_rows,
        other_rows,
        out_rows,
        keep_rows if keep else keep_rows[:0],
        shares,
        LANCZOS4_TAPS,
        out,
    )
