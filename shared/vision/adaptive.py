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
of unit stride. The branching int loop it replaced ran at ~0.1-0.2x bwdif on an AVX2 EPYC;
the output is bit-identical (tested against the per-pixel reference).
"""

from __future__ import annotations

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


@numba.njit(cache=True, nogil=True, fastmath={"nnan", "ninf", "nsz"})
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
    """One output row, branch-free: every prediction is computed for every pixel and the
    answer selected, so LLVM vectorises the loop.

    The integer formula is evaluated in float32, exactly: every intermediate is an integer
    below 2^24 in magnitude (the largest, bwdif's high band, stays under 2^23), and each
    right shift by k is a floor of a division by 2^k, also exact. float32, because numba
    widens int32 arithmetic to int64 (4 lanes of AVX2 instead of 8); ``fastmath`` only as
    far as no NaN, no infinity and no signed zero (plain vminps/vmaxps), never reassociation.
    """
    for x in range(row.shape[0]):
        c, e, p, n = _F(c0[x]), _F(c1[x]), _F(p0[x]), _F(n0[x])
        d = np.floor((p + n) * _HALF)
        td0 = abs(p - n)
        td1 = np.floor((abs(_F(pa[x]) - c) + abs(_F(pb[x]) - e)) * _HALF)
        td2 = np.floor((abs(_F(na[x]) - c) + abs(_F(nb[x]) - e)) * _HALF)
        still = max(np.floor(td0 * _HALF), max(td1, td2))  # 0: static, temporal value
        up = _F(pm2[x]) + _F(nm2[x])
        down = _F(pp2[x]) + _F(np2[x])
        b = np.floor(up * _HALF) - c
        f = np.floor(down * _HALF) - e
        hi = max(d - e, max(d - c, min(b, f)))
        lo = min(d - e, min(d - c, max(b, f)))
        diff = max(still, max(lo, -hi))
        far = _F(pm4[x]) + _F(nm4[x]) + _F(pp4[x]) + _F(np4[x])
        high = np.floor((_F(_HF0) * (p + n) - _F(_HF1) * (up + down) + _F(_HF2) * far) * _QUARTER)
        near = _F(cm1[x]) + _F(c2[x])
        edge = np.floor((high + _F(_LF0) * (c + e) - _F(_LF1) * near) * _INV_8192)
        acc = t0 * (c + e) + t1 * near + t2 * (_F(cm2[x]) + _F(c3[x]))
        lanczos = np.floor((acc + t3 * (_F(cm3[x]) + _F(c4[x])) + _F(4096)) * _INV_8192)
        value = edge if abs(c - e) > td0 else lanczos
        value = min(max(value, d - diff), d + diff)
        value = min(max(value, _F(0)), _F(255))
        row[x] = np.uint8(d if still == 0 else value)


@numba.njit(cache=True, nogil=True)
def _kernel(  # noqa: PLR0913 - five frames, three index tables and the output
    prev2: NDArray[np.uint8],
    prev1: NDArray[np.uint8],
    cur: NDArray[np.uint8],
    next1: NDArray[np.uint8],
    next2: NDArray[np.uint8],
    cur_rows: NDArray[np.int64],
    other_rows: NDArray[np.int64],
    out_rows: NDArray[np.int64],
    taps: NDArray[np.int32],
    out: NDArray[np.uint8],
) -> None:  # pragma: no cover - compiled; exercised through interpolate_missing
    t0, t1, t2, t3 = _F(taps[3]), _F(taps[2]), _F(taps[1]), _F(taps[0])
    for m in range(out_rows.shape[0]):
        r = cur_rows[m]
        o = other_rows[m]
        _row(cur[r[0]], cur[r[1]], cur[r[2]], cur[r[3]], cur[r[4]], cur[r[5]], cur[r[6]],
             cur[r[7]], prev2[r[3]], prev2[r[4]], next2[r[3]], next2[r[4]],
             prev1[o[0]], prev1[o[1]], prev1[o[2]], prev1[o[3]], prev1[o[4]],
             next1[o[0]], next1[o[1]], next1[o[2]], next1[o[3]], next1[o[4]],
             t0, t1, t2, t3, out[out_rows[m]])  # fmt: skip


def interpolate_missing(
    frames: tuple[Any, Any, Any, Any, Any], parity: int, out: NDArray[np.uint8]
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
        others are left as they are.
    """
    planes = tuple(np.ascontiguousarray(f) for f in frames)  # no copy for whole planes
    height = planes[2].shape[0]
    n_cur = len(range(parity, height, 2))
    count = len(range(1 - parity, height, 2))
    m = np.arange(count, dtype=np.int64)
    # Missing row m lies between field rows m - parity and m - parity + 1; field row k of
    # parity q is frame row 2 k + q.
    cur_rows = 2 * mirror_index((m - parity)[:, None] + np.arange(-3, 5), n_cur) + parity
    other = 1 - parity
    other_rows = 2 * mirror_index(m[:, None] + np.arange(-2, 3), count) + other
    prev2, prev1, cur, next1, next2 = planes
    _kernel(
        prev2, prev1, cur, next1, next2, cur_rows, other_rows, 2 * m + other, LANCZOS4_TAPS, out
    )
