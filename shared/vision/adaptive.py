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

All arithmetic is integer (taps scaled by 2^13), so the output is deterministic across
machines. Measured against FFmpeg's ``bwdif`` in ``telemed bench deinterlace``.

The loops are compiled with numba (one pass per pixel; a per-pixel Python loop would be
~1000x slower); the first call in a process compiles them (cached on disk afterwards).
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


@numba.njit(cache=True, nogil=True)
def _kernel(  # noqa: PLR0913 - five fields, two index tables and the output
    prev2: NDArray[np.uint8],
    prev1: NDArray[np.uint8],
    cur: NDArray[np.uint8],
    next1: NDArray[np.uint8],
    next2: NDArray[np.uint8],
    cur_rows: NDArray[np.int64],
    other_rows: NDArray[np.int64],
    taps: NDArray[np.int32],
    out: NDArray[np.uint8],
) -> None:  # pragma: no cover - compiled; exercised through interpolate_missing
    count, width = out.shape
    t0, t1, t2, t3 = taps[3], taps[2], taps[1], taps[0]
    for m in range(count):
        r = cur_rows[m]
        o = other_rows[m]
        cm3, cm2, cm1, c0 = cur[r[0]], cur[r[1]], cur[r[2]], cur[r[3]]
        c1, c2, c3, c4 = cur[r[4]], cur[r[5]], cur[r[6]], cur[r[7]]
        pa, pb = prev2[r[3]], prev2[r[4]]
        na, nb = next2[r[3]], next2[r[4]]
        pm4, pm2, p0, pp2, pp4 = prev1[o[0]], prev1[o[1]], prev1[o[2]], prev1[o[3]], prev1[o[4]]
        nm4, nm2, n0, np2, np4 = next1[o[0]], next1[o[1]], next1[o[2]], next1[o[3]], next1[o[4]]
        row = out[m]
        for x in range(width):
            c = np.int32(c0[x])
            e = np.int32(c1[x])
            p = np.int32(p0[x])
            n = np.int32(n0[x])
            d = (p + n) >> 1
            td0 = abs(p - n)
            td1 = (abs(np.int32(pa[x]) - c) + abs(np.int32(pb[x]) - e)) >> 1
            td2 = (abs(np.int32(na[x]) - c) + abs(np.int32(nb[x]) - e)) >> 1
            diff = max(td0 >> 1, td1, td2)
            if diff == 0:
                row[x] = d
                continue
            up = np.int32(pm2[x]) + np.int32(nm2[x])
            down = np.int32(pp2[x]) + np.int32(np2[x])
            b = (up >> 1) - c
            f = (down >> 1) - e
            dc = d - c
            de = d - e
            hi = max(de, dc, min(b, f))
            lo = min(de, dc, max(b, f))
            diff = max(diff, lo, -hi)
            if abs(c - e) > td0:
                far = np.int32(pm4[x]) + np.int32(nm4[x]) + np.int32(pp4[x]) + np.int32(np4[x])
                high = (_HF0 * (p + n) - _HF1 * (up + down) + _HF2 * far) >> 2
                value = (high + _LF0 * (c + e) - _LF1 * (np.int32(cm1[x]) + np.int32(c2[x]))) >> 13
            else:
                acc = (
                    t0 * (c + e)
                    + t1 * (np.int32(cm1[x]) + np.int32(c2[x]))
                    + t2 * (np.int32(cm2[x]) + np.int32(c3[x]))
                    + t3 * (np.int32(cm3[x]) + np.int32(c4[x]))
                )
                value = (acc + 4096) >> 13
            value = min(max(value, d - diff), d + diff)
            row[x] = min(max(value, 0), 255)


def interpolate_missing(
    fields: tuple[Any, Any, Any, Any, Any], parity: int, out: NDArray[np.uint8]
) -> None:
    """Fill ``out`` with the missing rows of the middle field.

    Parameters
    ----------
    fields : five (h, W) uint8 arrays
        Fields ``t-2, t-1, t, t+1, t+2``; ``t-2, t, t+2`` have parity ``parity``, ``t-1`` and
        ``t+1`` the other parity.
    parity : {0, 1}
        0 when field ``t`` is the top field (even frame rows).
    out : (count, W) uint8 array
        The missing rows in frame order (frame rows ``1 - parity, 3 - parity, ...``).
    """
    prev2, prev1, cur, next1, next2 = fields
    count = out.shape[0]
    m = np.arange(count, dtype=np.int64)
    # Missing row m lies between field rows m - parity and m - parity + 1.
    cur_rows = mirror_index((m - parity)[:, None] + np.arange(-3, 5), cur.shape[0])
    other_rows = mirror_index(m[:, None] + np.arange(-2, 3), prev1.shape[0])
    _kernel(prev2, prev1, cur, next1, next2, cur_rows, other_rows, LANCZOS4_TAPS, out)
