"""Temporal lossless coding of a video's ROI (issue 17): frame t predicted also from t - 1.

A stream is a sequence of **units**, one per frame:

- a **key unit** codes its frame intra-only: its payload is a complete lossless stream
  (:func:`shared.codec.lossless.encode`, the ROI as a bitmap), so a decoder can start at any
  key unit, and a lost unit is recovered at the next one;
- a **delta unit** codes the same ROI from the previous decoded frames t - 1 and (when the
  unit before was a delta unit too) t - 2. Per block of :data:`BLOCK` x :data:`BLOCK`
  pixels holding ROI pixels the encoder picks a quarter-sample motion vector into t - 1
  (SAD over the block's ROI pixels: every second integer vector within +-:data:`SEARCH`
  of 0 and within +-:data:`SEARCH_NEAR` of two more centres, the best vector of a coarse
  search on 4 x 4 cell sums within +-:data:`SEARCH_FAR` and the median of the left, upper
  and upper-right blocks' vectors (fast motion), then integer, half and quarter
  refinements), one into t - 2 (searched about twice the first, refined for the mean of
  both references), and one of :data:`N_MODES` modes by the smaller sum of absolute
  residuals; all are signalled per block. The sub-sample interpolation is chosen per unit,
  the one whose blocks' chosen residual sums are smaller (the unit's first coded bit):
  bilinear, or H.264's luma filter (6-tap half samples, quarter samples averaged: a clip
  that was H.264 once is predicted as its coder did). Adaptive binary contexts code the
  modes and vectors (the mode under the left block's mode, the t - 1 vector as its
  difference to the median of the left, upper and upper-right blocks', the t - 2 vector
  as its difference to twice the t - 1 vector). Then, per ROI pixel in raster
  order, the block's predictor (``mc``: t - 1 at the block's vector, ``mb``: the mean of
  ``mc`` and t - 2 at its vector; ``d = x - mc``, ``db = x - mb``):

  ====  ==============================================================================
  mode  prediction
  ====  ==============================================================================
  0     intra: CALIC's GAP from W, WW, N, NN, NW, NE, NNE (as :mod:`planecoder`)
  1     ``mc`` (the frame difference predicted as 0: noise-dominated blocks)
  2     ``mc + MED(d_W, d_N, d_NW)`` (the frame difference predicted from its neighbours)
  3     ``mc + MED(d) / 2``
  4     ``(GAP + mc + 1) / 2`` (two predictions averaged: their noise partly cancels)
  5-7   as 1, 2 and 4 with ``mb`` and ``db``
  8     the blend: modes 0-7 weighted per pixel by the inverse square of their recent
        absolute errors at W, N (twice), NW and NE (integer arithmetic)
  ====  ==============================================================================

  corrected by the mean error of its context (CALIC's bias cancellation, per mode, texture
  bits of the neighbourhood and error energy), the residual mapped and coded as in
  :mod:`planecoder` (zero flag, exponent, mantissa) under contexts of the error energy and
  the mode. Pixels outside the ROI are never coded: both sides hold there frame t - 1's
  ROI extended to the whole picture (each row's nearest ROI pixel, rows without one the
  nearest such row), which is also what vectors pointing out of the ROI read.
- a delta unit whose blocks are mostly intra (:data:`CUT_SHARE`: a scene cut) is also
  coded as a key unit, and the smaller kept.

Unit layout (big-endian)::

    magic "TMTU" | version u8 | kind u8 (0 key, 1 delta) | index u32 | width u16 | height u16
    | crc32 u32 of the reference's ROI samples (delta; 0 for a key) | crc32 u32 of this
    frame's ROI samples | key: the lossless stream | delta: length u32 + range-coded bytes

A delta unit names its index and its reference's checksum: the decoder refuses it unless it
holds exactly that reference (the unit before it, decoded), so after a lost or corrupt unit
every unit that depends on it is refused with :class:`CodecError` until the next key unit.
The ROI is carried by key units only: the encoder starts a key unit whenever the ROI
changes. Only 8-bit gray planes (H, W) are coded.
"""

from __future__ import annotations

import struct
import zlib
from collections.abc import Iterable, Sequence

import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec import lossless
from shared.codec.lossless import CodecError, Decoded
from shared.codec.planecoder import texture_bits
from shared.codec.rangecoder import (
    decode_bit,
    encode_bit,
    finish,
    min_bytes_read,
    new_decoder,
    new_encoder,
    new_model,
)

MAGIC = b"TMTU"
VERSION = 2
KIND_KEY, KIND_DELTA = 0, 1
#: Block side (pixels) of the per-block mode and motion vector.
BLOCK = 16
#: Motion search range about the zero vector (pixels, each axis).
SEARCH = 16
#: Range of the coarse search (pixels, each axis) on the planes downsampled 4:1, whose best
#: vector, like the median of the neighbours' vectors, is then searched about by
#: :data:`SEARCH_NEAR` pixels: fast motion beyond SEARCH is followed.
SEARCH_FAR = 48
SEARCH_NEAR = 4
#: Single predictors (modes 0 .. N_PRED - 1) and, the last mode, their blend.
N_PRED = 8
MODE_BLEND = N_PRED
#: Modes per block (the module docstring's table).
N_MODES = N_PRED + 1
_HEAD = struct.Struct(">4sBBIHHII")
#: A delta unit whose blocks are this share intra or more is also coded as a key unit,
#: and the smaller kept (a scene cut: the key unit then also starts a new key interval).
CUT_SHARE = 0.4
_THRESHOLDS = np.array([5, 15, 25, 42, 60, 85, 140], np.int64)  # CALIC's error energy
N_ENERGY = 8
MAX_EXP = 8
_MID = 128
_MAXVAL = 255
_TAPS = np.array([1, -5, 20, 20, -5, 1], np.int64)
#: Largest vector component into t - 1 and into t - 2 (quarter samples): the search
#: reaches SEARCH pixels about 0, and about twice the t - 1 vector.
_REACH1 = 4 * (SEARCH_FAR + SEARCH_NEAR)
_REACH2 = 2 * _REACH1
#: Margin of the padded references: any vector within reach reads inside them.
_PAD = _REACH2 // 4 + 2

# Model layout: zero flags [q][2], exponent bits [q][MAX_EXP], mantissa heads
# [q][MAX_EXP][2][2], mantissa tails [MAX_EXP][MAX_EXP], block modes [left mode + 1][bit],
# vector components [axis][zero, sign, magnitude bits].
_NQ = N_ENERGY * N_MODES
_ZERO = 0
_EXP = _ZERO + _NQ * 2
_HEADC = _EXP + _NQ * MAX_EXP
_TAIL = _HEADC + _NQ * MAX_EXP * 4
_MODE = _TAIL + MAX_EXP * MAX_EXP
_MV = _MODE + (N_MODES + 1) * N_MODES
_MV_EXP = 10  # magnitudes below 2**10 = 1024 > 2 _REACH2
_MV_PER_AXIS = 2 + 2 * _MV_EXP
_FILTER = _MV + 4 * _MV_PER_AXIS
MODEL_SIZE = _FILTER + 1
_BIAS_PER_MODE = 256 * 4


def model_size() -> int:
    """Number of binary contexts a delta unit's model holds."""
    return MODEL_SIZE


# --- the reference -------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _extend(  # pragma: no cover - compiled
    frame: NDArray[np.uint8], mask: NDArray[np.uint8], out: NDArray[np.int32]
) -> None:
    """``out`` ((H + 2 P, W + 2 P) int32, P = :data:`_PAD`): ``frame`` inside ``mask``,
    outside it each row's nearest ROI pixel (ties: the left one), rows without ROI pixels
    the nearest row with some (ties: the upper), the margins the edges replicated."""
    h, w = frame.shape
    p = _PAD
    has = np.zeros(h, np.bool_)
    left = np.empty(w, np.int64)
    for y in range(h):
        last = -1
        for x in range(w):
            if mask[y, x]:
                last = x
            left[x] = last
        nxt = -1
        for x in range(w - 1, -1, -1):
            if mask[y, x]:
                nxt = x
            a = left[x]
            if a < 0 and nxt < 0:
                break
            if a < 0:
                src = nxt
            elif nxt < 0:
                src = a
            else:
                src = a if x - a <= nxt - x else nxt
            out[y + p, x + p] = frame[y, src]
        has[y] = last >= 0
    for y in range(h):
        if has[y]:
            continue
        best = -1
        for dist in range(1, h):
            if y - dist >= 0 and has[y - dist]:
                best = y - dist
                break
            if y + dist < h and has[y + dist]:
                best = y + dist
                break
        for x in range(w):
            out[y + p, x + p] = out[best + p, x + p] if best >= 0 else _MID
    for y in range(p, h + p):
        for x in range(p):
            out[y, x] = out[y, p]
            out[y, w + p + x] = out[y, w + p - 1]
    for y in range(p):
        for x in range(w + 2 * p):
            out[y, x] = out[p, x]
            out[h + p + y, x] = out[h + p - 1, x]


def reference(frame: NDArray[np.generic], mask: NDArray[np.bool_]) -> NDArray[np.int32]:
    """The padded reference a decoded frame gives the next delta unit.

    Parameters
    ----------
    frame : (H, W) uint8
        The decoded frame (exact inside ``mask``).
    mask : (H, W) bool
        Its ROI (not empty).

    Returns
    -------
    (H + 2 P, W + 2 P) int32
        P = :data:`_PAD` pixels of margin (any vector within reach reads inside);
        see :func:`_extend`.
    """
    h, w = frame.shape
    out = np.empty((h + 2 * _PAD, w + 2 * _PAD), np.int32)
    _extend(np.ascontiguousarray(frame), mask.astype(np.uint8), out)
    return out


@numba.njit(cache=True, nogil=True)
def upsample(  # pragma: no cover - compiled
    ref: NDArray[np.int32], six: bool, out: NDArray[np.int32]
) -> None:
    """``out`` (16, H, W): ``ref`` at the 16 quarter-sample phases (fy * 4 + fx): with
    ``six`` by H.264's luma interpolation (6-tap half samples, quarter samples averaged),
    else bilinear between the four nearest samples, rounded; taps beyond the edges read
    the edge."""
    hp, wp = ref.shape
    if not six:
        for y in range(hp):
            y1 = min(y + 1, hp - 1)
            for x in range(wp):
                x1 = min(x + 1, wp - 1)
                a = ref[y, x]
                b = ref[y, x1]
                c = ref[y1, x]
                e = ref[y1, x1]
                for fy in range(4):
                    for fx in range(4):
                        out[fy * 4 + fx, y, x] = (
                            (4 - fy) * ((4 - fx) * a + fx * b) + fy * ((4 - fx) * c + fx * e) + 8
                        ) >> 4
        return
    b1 = np.empty((hp, wp), np.int32)
    bh = np.empty((hp, wp), np.int32)
    hh = np.empty((hp, wp), np.int32)
    jj = np.empty((hp, wp), np.int32)
    for y in range(hp):
        for x in range(wp):
            s = 0
            for k in range(6):
                xx = min(max(x - 2 + k, 0), wp - 1)
                s += _TAPS[k] * ref[y, xx]
            b1[y, x] = s
            bh[y, x] = min(max((s + 16) >> 5, 0), _MAXVAL)
            s = 0
            for k in range(6):
                yy = min(max(y - 2 + k, 0), hp - 1)
                s += _TAPS[k] * ref[yy, x]
            hh[y, x] = min(max((s + 16) >> 5, 0), _MAXVAL)
    for y in range(hp):
        for x in range(wp):
            s = 0
            for k in range(6):
                yy = min(max(y - 2 + k, 0), hp - 1)
                s += _TAPS[k] * b1[yy, x]
            jj[y, x] = min(max((s + 512) >> 10, 0), _MAXVAL)
    for y in range(hp):
        y1 = min(y + 1, hp - 1)
        for x in range(wp):
            x1 = min(x + 1, wp - 1)
            g = ref[y, x]
            b = bh[y, x]
            h = hh[y, x]
            j = jj[y, x]
            m = hh[y, x1]
            sb = bh[y1, x]
            out[0, y, x] = g
            out[1, y, x] = (g + b + 1) >> 1
            out[2, y, x] = b
            out[3, y, x] = (ref[y, x1] + b + 1) >> 1
            out[4, y, x] = (g + h + 1) >> 1
            out[5, y, x] = (b + h + 1) >> 1
            out[6, y, x] = (b + j + 1) >> 1
            out[7, y, x] = (b + m + 1) >> 1
            out[8, y, x] = h
            out[9, y, x] = (h + j + 1) >> 1
            out[10, y, x] = j
            out[11, y, x] = (j + m + 1) >> 1
            out[12, y, x] = (ref[y1, x] + h + 1) >> 1
            out[13, y, x] = (h + sb + 1) >> 1
            out[14, y, x] = (j + sb + 1) >> 1
            out[15, y, x] = (m + sb + 1) >> 1


def upsampled(refs: NDArray[np.int32], six: bool, mask: NDArray[np.bool_]) -> NDArray[np.int32]:
    """(2, 16, H, W) int32: both references at every quarter-sample phase (:func:`upsample`)
    where a vector within reach from an ROI pixel of ``mask`` (H - 2 P, W - 2 P) reads,
    zero elsewhere (the same values as the whole plane's: the window is interpolated with
    its taps' margins)."""
    hp, wp = refs.shape[1:]
    out = np.zeros((refs.shape[0], 16, hp, wp), np.int32)
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        return out
    m = 3  # the 6-tap filter's reach
    ya, yb = max(int(rows[0]) - m, 0), min(int(rows[-1]) + 2 * _PAD + 1 + m, hp)
    xa, xb = max(int(cols[0]) - m, 0), min(int(cols[-1]) + 2 * _PAD + 1 + m, wp)
    tmp = np.empty((16, yb - ya, xb - xa), np.int32)
    for i in range(refs.shape[0]):
        upsample(np.ascontiguousarray(refs[i, ya:yb, xa:xb]), six, tmp)
        out[i, :, ya:yb, xa:xb] = tmp
    return out


# --- prediction ----------------------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _gap(r: NDArray[np.int32], y: int, x: int) -> tuple[int, int, int]:  # pragma: no cover
    """(GAP prediction, texture bits, gradient energy) at (y, x) of the padded plane ``r``
    (the caller's coordinates already offset by the margin: every neighbour exists)."""
    w = r[y, x - 1]
    n = r[y - 1, x]
    ww = r[y, x - 2]
    nn = r[y - 2, x]
    nw = r[y - 1, x - 1]
    ne = r[y - 1, x + 1]
    nne = r[y - 2, x + 1]
    dh = abs(w - ww) + abs(n - nw) + abs(n - ne)
    dv = abs(w - nw) + abs(n - nn) + abs(ne - nne)
    diff = dv - dh
    if diff > 80:
        p = w
    elif diff < -80:
        p = n
    else:
        p2 = 2 * (w + n) + (ne - nw)
        if diff > 32:
            p2 = (p2 + 4 * w) >> 1
        elif diff > 8:
            p2 = (3 * p2 + 4 * w) >> 2
        elif diff < -32:
            p2 = (p2 + 4 * n) >> 1
        elif diff < -8:
            p2 = (3 * p2 + 4 * n) >> 2
        p = (p2 + 2) >> 2
    return p, texture_bits(w, n, ww, nn, nw, ne, p), dh + dv


@numba.njit(cache=True, inline="always")
def _med(a: int, b: int, c: int) -> int:  # pragma: no cover - compiled
    if c >= max(a, b):
        return min(a, b)
    if c <= min(a, b):
        return max(a, b)
    return a + b - c


@numba.njit(cache=True, inline="always")
def _predict(  # pragma: no cover - compiled
    r: NDArray[np.int32],
    d1: NDArray[np.int32],
    db: NDArray[np.int32],
    y: int,
    x: int,
    mc1: int,
    mb: int,
    mode: int,
) -> tuple[int, int, int]:
    """(prediction, texture bits, energy) of single predictor ``mode`` at padded (y, x).

    ``mc1`` is frame t - 1 at the block's vector, ``mb`` the mean of it and frame t - 2 at
    its vector (``mc1`` when there is no t - 2); ``d1``, ``db`` the frame's differences to
    them (0 outside the ROI)."""
    if mode == 0:
        return _gap(r, y, x)
    d = db if mode >= 5 else d1
    base = mb if mode >= 5 else mc1
    dw = d[y, x - 1]
    dn = d[y - 1, x]
    dnw = d[y - 1, x - 1]
    dne = d[y - 1, x + 1]
    dww = d[y, x - 2]
    dnn = d[y - 2, x]
    grad = abs(dw - dww) + abs(dn - dnw) + abs(dn - dne) + abs(dw - dnw) + abs(dn - dnn)
    if mode == 4 or mode == 7:
        g, _, ge = _gap(r, y, x)
        p = (g + base + 1) >> 1
        return p, texture_bits(dw, dn, dww, dnn, dnw, dne, p - base), (grad + ge) >> 1
    if mode == 1 or mode == 5:
        dp = 0
    elif mode == 2 or mode == 6:
        dp = _med(dw, dn, dnw)
    else:
        dp = _med(dw, dn, dnw) >> 1
    return base + dp, texture_bits(dw, dn, dww, dnn, dnw, dne, dp), grad + (abs(dw) + abs(dn))


@numba.njit(cache=True, inline="always")
def _mc(up: NDArray[np.int32], y: int, x: int, vy: int, vx: int) -> int:  # pragma: no cover
    """The reference at padded (y, x) displaced by the quarter-sample vector (vy, vx)
    (``up``: its 16 phases, :func:`upsample`)."""
    return int(up[(vy & 3) * 4 + (vx & 3), y + (vy >> 2), x + (vx >> 2)])


@numba.njit(cache=True, inline="always")
def _sad(  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    ref: NDArray[np.int32],
    mask: NDArray[np.uint8],
    y0: int,
    y1: int,
    x0: int,
    x1: int,
    vy: int,
    vx: int,
) -> int:
    p = _PAD
    sad = 0
    for y in range(y0, y1):
        for x in range(x0, x1):
            if mask[y, x]:
                sad += abs(plane[y + p, x + p] - _mc(ref, y + p, x + p, vy, vx))
    return sad


@numba.njit(cache=True, inline="always")
def _blend(  # pragma: no cover - compiled
    r: NDArray[np.int32],
    d1: NDArray[np.int32],
    db: NDArray[np.int32],
    err: NDArray[np.int32],
    y: int,
    x: int,
    mc1: int,
    mb: int,
    preds: NDArray[np.int64],
) -> tuple[int, int, int]:
    """(prediction, texture bits, energy) of the blend at padded (y, x): every single
    predictor's value (into ``preds``), weighted by the inverse square of its absolute
    errors at W, N (twice each), NW and NE (``err``: (N_PRED, H + 2 P, W + 2 P))."""
    acc = 0
    total = 0
    smin = 1 << 30
    for k in range(N_PRED):
        pk, _, _ = _predict(r, d1, db, y, x, mc1, mb, k)
        preds[k] = pk
        s = 2 * (err[k, y, x - 1] + err[k, y - 1, x]) + err[k, y - 1, x - 1] + err[k, y - 1, x + 1]
        wk = (1 << 24) // (1 + s * s)
        acc += wk * pk
        total += wk
        smin = min(smin, s)
    pb = (acc + (total >> 1)) // total
    t = texture_bits(
        db[y, x - 1], db[y - 1, x], db[y, x - 2], db[y - 2, x], db[y - 1, x - 1],
        db[y - 1, x + 1], pb - mb,
    )  # fmt: skip
    return pb, t, smin


# --- the encoder's decisions ---------------------------------------------------------------


@numba.njit(cache=True, inline="always")
def _sad2(  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    ups: NDArray[np.int32],
    mask: NDArray[np.uint8],
    y0: int,
    y1: int,
    x0: int,
    x1: int,
    v: NDArray[np.int64],
) -> int:
    """SAD of the block against the mean of both references at vectors ``v`` (4,)."""
    p = _PAD
    sad = 0
    for y in range(y0, y1):
        for x in range(x0, x1):
            if mask[y, x]:
                a = _mc(ups[0], y + p, x + p, v[0], v[1])
                b = _mc(ups[1], y + p, x + p, v[2], v[3])
                sad += abs(plane[y + p, x + p] - ((a + b + 1) >> 1))
    return sad


@numba.njit(cache=True, inline="always")
def _median3(a: int, b: int, c: int) -> int:  # pragma: no cover - compiled
    return max(min(a, b), min(max(a, b), c))


@numba.njit(cache=True, inline="always")
def _grid_search(  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    ref: NDArray[np.int32],
    mask: NDArray[np.uint8],
    y0: int,
    y1: int,
    x0: int,
    x1: int,
    cy: int,
    cx: int,
    radius: int,
    reach: int,
    best: NDArray[np.int64],
) -> None:
    """Every second integer vector within ``radius`` pixels of (cy, cx) (quarter samples,
    a multiple of 4) and inside +-``reach``, its rough cost in bits (distance to the
    centre) added; ``best`` (SAD, vy, vx, cy, cx) updated where one is better."""
    for dy in range(-radius, radius + 1, 2):
        for dx in range(-radius, radius + 1, 2):
            vy, vx = cy + 4 * dy, cx + 4 * dx
            if abs(vy) > reach or abs(vx) > reach:
                continue
            sad = _sad(plane, ref, mask, y0, y1, x0, x1, vy, vx) + 4 * (abs(dy) + abs(dx))
            if best[0] < 0 or sad < best[0]:
                best[0], best[1], best[2], best[3], best[4] = sad, vy, vx, cy, cx


@numba.njit(cache=True, inline="always")
def _refine(  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    ref: NDArray[np.int32],
    mask: NDArray[np.uint8],
    y0: int,
    y1: int,
    x0: int,
    x1: int,
    reach: int,
    best: NDArray[np.int64],
) -> tuple[int, int]:
    """The integer, half and quarter samples around ``best``'s vector: the best one."""
    by, bx, cy, cx = best[1], best[2], best[3], best[4]
    bsad = best[0]
    for step in (4, 2, 1):
        oy, ox = by, bx
        for sy in range(-1, 2):
            for sx in range(-1, 2):
                vy, vx = oy + step * sy, ox + step * sx
                if (sy == 0 and sx == 0) or abs(vy) > reach or abs(vx) > reach:
                    continue
                sad = _sad(plane, ref, mask, y0, y1, x0, x1, vy, vx)
                sad += (abs(vy - cy) + abs(vx - cx)) >> 2
                if sad < bsad:
                    bsad, by, bx = sad, vy, vx
    return by, bx


@numba.njit(cache=True, inline="always")
def _search(  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    ref: NDArray[np.int32],
    mask: NDArray[np.uint8],
    y0: int,
    y1: int,
    x0: int,
    x1: int,
    cy: int,
    cx: int,
    reach: int,
    best: NDArray[np.int64],
) -> tuple[int, int]:
    """The quarter-sample vector of the smallest SAD within ``SEARCH`` pixels of (cy, cx)
    (quarter samples, a multiple of 4) and inside +-``reach``: every second integer vector,
    then the integer ones, the half and the quarter samples around the best (a vector's
    rough cost in bits added)."""
    best[0] = -1
    _grid_search(plane, ref, mask, y0, y1, x0, x1, cy, cx, SEARCH, reach, best)
    return _refine(plane, ref, mask, y0, y1, x0, x1, reach, best)


@numba.njit(cache=True, nogil=True)
def _coarse(plane: NDArray[np.int32], out: NDArray[np.int32]) -> None:  # pragma: no cover
    """``out`` ((Hp - o) // 4, (Wp - o) // 4), o = :data:`_PAD` % 4: sums of the padded
    ``plane``'s whole 4 x 4 cells, the cells aligned with the picture (from row and column
    o; a larger ``out`` would read past the plane's last row and column)."""
    o = _PAD % 4
    for i in range(out.shape[0]):
        for j in range(out.shape[1]):
            s = 0
            for y in range(4 * i + o, 4 * i + o + 4):
                for x in range(4 * j + o, 4 * j + o + 4):
                    s += plane[y, x]
            out[i, j] = s


@numba.njit(cache=True, inline="always")
def _coarse_search(  # pragma: no cover - compiled
    p4: NDArray[np.int32], r4: NDArray[np.int32], y0: int, y1: int, x0: int, x1: int
) -> tuple[int, int]:
    """The whole-pixel vector (quarter samples) of the smallest SAD of the block's 4 x 4
    cells within :data:`SEARCH_FAR` pixels, in steps of 4 pixels (the cells)."""
    i0 = (y0 + _PAD) // 4
    i1 = i0 + (y1 - y0 + 3) // 4
    j0 = (x0 + _PAD) // 4
    j1 = j0 + (x1 - x0 + 3) // 4
    r = SEARCH_FAR // 4
    best = -1
    by, bx = 0, 0
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            sad = 0
            for i in range(i0, i1):
                for j in range(j0, j1):
                    sad += abs(p4[i, j] - r4[i + dy, j + dx])
            sad += 16 * (abs(dy) + abs(dx))
            if best < 0 or sad < best:
                best, by, bx = sad, dy, dx
    return 16 * by, 16 * bx


@numba.njit(cache=True, nogil=True)
def choose_blocks(  # noqa: PLR0912, PLR0915  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    refs: NDArray[np.int32],
    ups: NDArray[np.int32],
    two: bool,
    mask: NDArray[np.uint8],
    modes: NDArray[np.int32],
    mvs: NDArray[np.int32],
) -> int:
    """Per block: the motion vectors and the mode of the smallest sum of absolute residuals;
    returns the sum over the blocks of their chosen mode's.

    Parameters
    ----------
    plane : (H + 2 P, W + 2 P) int32
        The frame to code, padded like the references (outside the ROI: frame t - 1).
    refs : (2, H + 2 P, W + 2 P) int32
        The padded frames t - 1 and t - 2 (:func:`reference`).
    two : bool
        Whether frame t - 2 is there (else its vectors stay 0 and it is not read).
    mask : (H, W) uint8
    modes : (BH, BW) int32, output
        -1 for a block without ROI pixels, else 0 .. :data:`N_MODES` - 1.
    mvs : (BH, BW, 4) int32, output
        Quarter-sample (dy, dx) into t - 1, then into t - 2 (zeros for intra blocks).
    """
    h, w = mask.shape
    bh, bw = modes.shape
    p = _PAD
    d1 = np.zeros_like(plane)
    db = np.zeros_like(plane)
    err = np.zeros((N_PRED, plane.shape[0], plane.shape[1]), np.int32)
    preds = np.zeros(N_PRED, np.int64)
    cost = np.zeros(N_MODES, np.int64)
    v = np.zeros(4, np.int64)
    bs = np.zeros(5, np.int64)
    total = 0
    o = _PAD % 4  # the cells are aligned with the picture: whole cells from row / column o
    p4 = np.zeros(((plane.shape[0] - o) // 4, (plane.shape[1] - o) // 4), np.int32)
    r4 = np.zeros_like(p4)
    _coarse(plane, p4)
    _coarse(refs[0], r4)
    for by in range(bh):
        for bx in range(bw):
            y0, x0 = by * BLOCK, bx * BLOCK
            y1, x1 = min(y0 + BLOCK, h), min(x0 + BLOCK, w)
            count = 0
            for y in range(y0, y1):
                for x in range(x0, x1):
                    count += mask[y, x]
            modes[by, bx] = -1
            for i in range(4):
                mvs[by, bx, i] = 0
            if count == 0:
                continue
            bs[0] = -1
            _grid_search(plane, ups[0], mask, y0, y1, x0, x1, 0, 0, SEARCH, _REACH1, bs)
            fy, fx = _coarse_search(p4, r4, y0, y1, x0, x1)
            _grid_search(plane, ups[0], mask, y0, y1, x0, x1, fy, fx, SEARCH_NEAR, _REACH1, bs)
            a = mvs[by, bx - 1] if bx > 0 else mvs[by, bx]
            b = mvs[by - 1, bx] if by > 0 else a
            c = mvs[by - 1, bx + 1] if (by > 0 and bx + 1 < bw) else b
            my = _median3(a[0], b[0], c[0]) & ~3
            mx = _median3(a[1], b[1], c[1]) & ~3
            if (my != 0 or mx != 0) and (my != fy or mx != fx):
                _grid_search(plane, ups[0], mask, y0, y1, x0, x1, my, mx, SEARCH_NEAR, _REACH1, bs)
            v[0], v[1] = _refine(plane, ups[0], mask, y0, y1, x0, x1, _REACH1, bs)
            v[2], v[3] = 0, 0
            if two:
                v[2], v[3] = _search(
                    plane,
                    ups[1],
                    mask,
                    y0,
                    y1,
                    x0,
                    x1,
                    2 * v[0] & ~3,
                    2 * v[1] & ~3,
                    _REACH2,
                    bs,
                )
                best = _sad2(plane, ups, mask, y0, y1, x0, x1, v)
                for step in (2, 1):  # t - 2's vector refined for the mean of both
                    oy, ox = v[2], v[3]
                    ky, kx = oy, ox
                    for sy in range(-1, 2):
                        for sx in range(-1, 2):
                            if sy == 0 and sx == 0:
                                continue
                            v[2], v[3] = oy + step * sy, ox + step * sx
                            if abs(v[2]) > _REACH2 or abs(v[3]) > _REACH2:
                                continue
                            sad = _sad2(plane, ups, mask, y0, y1, x0, x1, v)
                            if sad < best:
                                best, ky, kx = sad, v[2], v[3]
                    v[2], v[3] = ky, kx
            # The frame differences over the block and its causal rim, at these vectors.
            for y in range(max(y0 - 2, 0), y1):
                for x in range(max(x0 - 2, 0), min(x1 + 1, w)):
                    a = _mc(ups[0], y + p, x + p, v[0], v[1])
                    b = _mc(ups[1], y + p, x + p, v[2], v[3]) if two else a
                    inside = mask[y, x] != 0
                    d1[y + p, x + p] = plane[y + p, x + p] - a if inside else 0
                    db[y + p, x + p] = plane[y + p, x + p] - ((a + b + 1) >> 1) if inside else 0
            for m in range(N_MODES):
                cost[m] = 0
            for y in range(max(y0 - 1, 0), y1):
                for x in range(max(x0 - 1, 0), min(x1 + 1, w)):
                    if mask[y, x] == 0:
                        continue
                    a = _mc(ups[0], y + p, x + p, v[0], v[1])
                    b = _mc(ups[1], y + p, x + p, v[2], v[3]) if two else a
                    val = plane[y + p, x + p]
                    pb, _, _ = _blend(plane, d1, db, err, y + p, x + p, a, (a + b + 1) >> 1, preds)
                    for k in range(N_PRED):
                        err[k, y + p, x + p] = abs(val - preds[k])
                    if y < y0 or x < x0 or x >= x1:
                        continue  # the causal rim: errors only
                    for k in range(N_PRED):
                        cost[k] += abs(val - preds[k])
                    cost[MODE_BLEND] += abs(val - pb)
            bm = 0
            for m in range(1, N_MODES):
                if cost[m] < cost[bm]:
                    bm = m
            modes[by, bx] = bm
            total += cost[bm]
            if bm != 0:
                for i in range(4):
                    mvs[by, bx, i] = v[i]
    return total


# --- the coder (one kernel for both sides) -------------------------------------------------


@numba.njit(cache=True, inline="always")
def _energy(delta: int) -> int:  # pragma: no cover - compiled
    q = 0
    while q < 7 and delta >= _THRESHOLDS[q]:
        q += 1
    return q


@numba.njit(cache=True, inline="always")
def _map(e: int, xt: int, flip: bool) -> int:  # pragma: no cover - compiled
    lo, hi = -xt, _MAXVAL - xt
    if flip:
        e, lo, hi = -e, -hi, -lo
    t = min(-lo, hi)
    a = abs(e)
    if a <= t:
        return 2 * a - 1 if e < 0 else 2 * a
    return t + a


@numba.njit(cache=True, inline="always")
def _unmap(m: int, xt: int, flip: bool) -> int:  # pragma: no cover - compiled
    lo, hi = -xt, _MAXVAL - xt
    if flip:
        lo, hi = -hi, -lo
    t = min(-lo, hi)
    if m <= 2 * t:
        e = -((m + 1) >> 1) if (m & 1) else (m >> 1)
    else:
        a = m - t
        e = a if hi > -lo else -a
    if flip:
        e = -e
    return xt + e


@numba.njit(cache=True, inline="always")
def _bit(  # pragma: no cover - compiled
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    decode: bool,
    ctx: int,
    bit: int,
) -> int:
    if decode:
        return decode_bit(st, buf, model, ctx)
    encode_bit(st, buf, model, ctx, bit)
    return bit


@numba.njit(cache=True, inline="always")
def _symbol(  # pragma: no cover - compiled
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    decode: bool,
    m: int,
    q: int,
    qz: int,
) -> int:
    """A mapped residual 0..255: zero flag, exponent in unary, mantissa (as planecoder)."""
    if _bit(st, buf, model, decode, _ZERO + qz, 0 if m == 0 else 1) == 0:
        return 0
    e = 0
    if not decode:
        while (m >> (e + 1)) != 0:
            e += 1
    k = 0
    while k < MAX_EXP - 1:
        if _bit(st, buf, model, decode, _EXP + q * MAX_EXP + k, 1 if k < e else 0) == 0:
            break
        k += 1
    e = k
    v = 1
    for j in range(e):
        if j < 2:
            ctx = _HEADC + ((q * MAX_EXP + e) * 2 + j) * 2 + (v & 1 if j == 1 else 0)
        else:
            ctx = _TAIL + e * MAX_EXP + j
        v = (v << 1) | _bit(st, buf, model, decode, ctx, (m >> (e - 1 - j)) & 1)
    return v


@numba.njit(cache=True, inline="always")
def _component(  # pragma: no cover - compiled
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    decode: bool,
    v: int,
    axis: int,
) -> int:
    """A vector component's difference (quarter samples, -8 SEARCH .. 8 SEARCH): zero
    flag, sign, then the magnitude's exponent in unary and its mantissa bits."""
    base = _MV + axis * _MV_PER_AXIS
    if _bit(st, buf, model, decode, base, 0 if v == 0 else 1) == 0:
        return 0
    neg = _bit(st, buf, model, decode, base + 1, 1 if v < 0 else 0)
    a = abs(v)
    e = 0
    if not decode:
        while (a >> (e + 1)) != 0:
            e += 1
    k = 0
    while k < _MV_EXP - 1:
        if _bit(st, buf, model, decode, base + 2 + k, 1 if k < e else 0) == 0:
            break
        k += 1
    mag = 1
    for j in range(k):
        mag = (mag << 1) | _bit(
            st, buf, model, decode, base + 2 + _MV_EXP + k, (a >> (k - 1 - j)) & 1
        )
    return -mag if neg else mag


@numba.njit(cache=True, nogil=True)
def code_blocks(  # pragma: no cover - compiled
    modes: NDArray[np.int32],
    mvs: NDArray[np.int32],
    two: bool,
    decode: bool,
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
) -> None:
    """Code (or decode into) the blocks' modes and vectors, raster order; blocks with mode
    -1 (no ROI pixels: both sides know them from the mask) are skipped. The t - 1 vector
    is coded as its difference to the median of the left, upper and upper-right blocks',
    the t - 2 vector (with ``two``) as its difference to twice the t - 1 vector. A decoded
    vector out of reach marks the stream corrupt (``st[3]``)."""
    bh, bw = modes.shape
    for by in range(bh):
        for bx in range(bw):
            if modes[by, bx] < 0:
                continue
            left = modes[by, bx - 1] if bx > 0 else -1
            base = _MODE + (left + 1) * N_MODES
            m = modes[by, bx]
            k = 0
            while k < N_MODES - 1:
                if _bit(st, buf, model, decode, base + k, 1 if k < m else 0) == 0:
                    break
                k += 1
            modes[by, bx] = k
            if k == 0:
                for i in range(4):
                    mvs[by, bx, i] = 0
                continue
            for axis in range(4 if two else 2):
                if axis < 2:
                    a = mvs[by, bx - 1, axis] if bx > 0 else 0
                    b = mvs[by - 1, bx, axis] if by > 0 else a
                    c = mvs[by - 1, bx + 1, axis] if (by > 0 and bx + 1 < bw) else b
                    pred = _median3(a, b, c)
                    reach = _REACH1
                else:
                    pred = 2 * mvs[by, bx, axis - 2]
                    reach = _REACH2
                diff = _component(st, buf, model, decode, mvs[by, bx, axis] - pred, axis)
                val = pred + diff
                if val < -reach or val > reach:
                    val = min(max(val, -reach), reach)
                    st[3] += 1 << 20  # only a corrupt stream gets here
                mvs[by, bx, axis] = val
            if not two:
                mvs[by, bx, 2] = 0
                mvs[by, bx, 3] = 0


@numba.njit(cache=True, nogil=True)
def code_pixels(  # noqa: PLR0913  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    refs: NDArray[np.int32],
    ups: NDArray[np.int32],
    two: bool,
    mask: NDArray[np.uint8],
    modes: NDArray[np.int32],
    mvs: NDArray[np.int32],
    decode: bool,
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
) -> None:
    """Code (or decode into ``plane``) the ROI pixels of a delta unit.

    Parameters
    ----------
    plane : (H + 2 P, W + 2 P) int32
        Encoding: the frame, padded, outside the ROI frame t - 1. Decoding: filled in,
        outside the ROI frame t - 1 (what the encoder's plane holds there).
    refs : (2, H + 2 P, W + 2 P) int32
        The padded frames t - 1 and t - 2 (:func:`reference`).
    two : bool
        Whether frame t - 2 is there.
    mask : (H, W) uint8
    modes, mvs : the blocks' modes (BH, BW) and vectors (BH, BW, 4), as coded.
    decode : bool
    st, buf, model : range coder state, buffer, and the model (:func:`model_size`).
    """
    h, w = mask.shape
    p = _PAD
    r = plane
    d1 = np.zeros_like(plane)
    db = np.zeros_like(plane)
    err = np.zeros((N_PRED, plane.shape[0], plane.shape[1]), np.int32)
    preds = np.zeros(N_PRED, np.int64)
    bias_sum = np.zeros(_BIAS_PER_MODE * N_MODES, np.int64)
    bias_n = np.zeros(_BIAS_PER_MODE * N_MODES, np.int64)
    if decode:
        for y in range(h + 2 * p):
            for x in range(w + 2 * p):
                r[y, x] = refs[0, y, x]
    for y in range(h):
        if decode and st[3] != 0:
            return  # ran off the end of the data (or a sample out of range): stop early
        ew = 0
        by = y // BLOCK
        for x in range(w):
            if mask[y, x] == 0:
                ew = 0
                continue
            bx = x // BLOCK
            mode = modes[by, bx]
            yy, xx = y + p, x + p
            mc1 = _mc(ups[0], yy, xx, mvs[by, bx, 0], mvs[by, bx, 1])
            mc2 = _mc(ups[1], yy, xx, mvs[by, bx, 2], mvs[by, bx, 3]) if two else mc1
            mb = (mc1 + mc2 + 1) >> 1
            pb, tb, gb = _blend(r, d1, db, err, yy, xx, mc1, mb, preds)
            if mode == MODE_BLEND:
                pr, texture, grad = pb, tb, gb
            else:
                pr, texture, grad = _predict(r, d1, db, yy, xx, mc1, mb, mode)
            q_energy = _energy(2 * grad + 2 * abs(ew))  # measured: 1.5 % below grad + 2|ew|
            c = mode * _BIAS_PER_MODE + texture * 4 + (q_energy >> 1)
            xt = pr
            flip = False
            n = bias_n[c]
            if n > 0:
                s = bias_sum[c]
                xt = pr + (2 * s + n) // (2 * n)
                flip = s < 0
            xt = min(max(xt, 0), _MAXVAL)
            q = q_energy + N_ENERGY * mode
            qz = q * 2 + (1 if (q_energy == 0 and ew == 0) else 0)
            if decode:
                mm = _symbol(st, buf, model, True, 0, q, qz)
                value = _unmap(mm, xt, flip)
                if value < 0 or value > _MAXVAL:  # only a corrupt stream gets here
                    value = min(max(value, 0), _MAXVAL)
                    st[3] += 1 << 20
                r[yy, xx] = value
            else:
                value = r[yy, xx]
                _symbol(st, buf, model, False, _map(value - xt, xt, flip), q, qz)
            d1[yy, xx] = value - mc1
            db[yy, xx] = value - mb
            for k in range(N_PRED):
                err[k, yy, xx] = abs(value - preds[k])
            ew = value - xt
            bias_sum[c] += value - pr
            bias_n[c] = n + 1
            if n + 1 >= 255:
                bias_sum[c] >>= 1
                bias_n[c] >>= 1


# --- units ---------------------------------------------------------------------------------


def _crc(frame: NDArray[np.generic], mask: NDArray[np.bool_]) -> int:
    return zlib.crc32(np.ascontiguousarray(frame[mask]).tobytes()) & 0xFFFFFFFF


def _grid(mask: NDArray[np.bool_]) -> NDArray[np.int32]:
    """(BH, BW) int32: 0 where a block holds ROI pixels, -1 elsewhere."""
    h, w = mask.shape
    bh, bw = -(-h // BLOCK), -(-w // BLOCK)
    padded = np.zeros((bh * BLOCK, bw * BLOCK), np.bool_)
    padded[:h, :w] = mask
    has = padded.reshape(bh, BLOCK, bw, BLOCK).any(axis=(1, 3))
    return np.where(has, 0, -1).astype(np.int32)


def _check_frame(frame: NDArray[np.generic], mask: NDArray[np.bool_]) -> None:
    if not (isinstance(frame, np.ndarray) and frame.ndim == 2 and frame.dtype == np.uint8):
        raise CodecError("temporal coding takes 8-bit gray frames (H, W) uint8")
    if not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == frame.shape):
        raise CodecError(f"the ROI must be a {frame.shape} bool mask")
    if not mask.any():
        raise CodecError("the ROI mask is empty")
    h, w = frame.shape
    if not (1 <= h < 1 << 16 and 1 <= w < 1 << 16) or h * w > lossless.MAX_PIXELS:
        raise CodecError(f"frame {w}x{h} is too large")


class TemporalEncoder:
    """Codes frames one at a time into units (key units every ``key_interval`` frames,
    whenever the ROI changes, and on request).

    Parameters
    ----------
    key_interval : int
        Frames from one key unit to the next (1: intra-only).
    """

    def __init__(self, key_interval: int = 30) -> None:
        if key_interval < 1:
            raise CodecError(f"the key interval must be >= 1, not {key_interval}")
        self.key_interval = key_interval
        self.index = 0
        self._since_key = 0
        self._mask: NDArray[np.bool_] | None = None
        self._ref: NDArray[np.int32] | None = None
        self._two = False
        self._crc = 0

    def encode(self, frame: NDArray[np.uint8], mask: NDArray[np.bool_], key: bool = False) -> bytes:
        """The next unit.

        Parameters
        ----------
        frame : (H, W) uint8
        mask : (H, W) bool
            The ROI (the pixels coded exactly); a change from the previous frame's starts a
            key unit.
        key : bool
            Force a key unit.

        Returns
        -------
        bytes
            One unit (:func:`TemporalDecoder.decode` reads it).
        """
        _check_frame(frame, mask)
        h, w = frame.shape
        crc = _crc(frame, mask)
        is_key = (
            key
            or self._ref is None
            or self._mask is None
            or self._since_key >= self.key_interval
            or self._mask.shape != mask.shape
            or not np.array_equal(self._mask, mask)
        )
        unit = b""
        if not is_key:
            assert self._ref is not None
            payload, intra_share = encode_delta(frame, mask, self._ref, self._two)
            head = _HEAD.pack(MAGIC, VERSION, KIND_DELTA, self.index, w, h, self._crc, crc)
            unit = head + struct.pack(">I", len(payload)) + payload
            is_key = intra_share >= CUT_SHARE  # a scene cut? the smaller unit is kept
        if is_key:
            head = _HEAD.pack(MAGIC, VERSION, KIND_KEY, self.index, w, h, 0, crc)
            key_unit = head + lossless.encode(frame, mask)
            if unit and len(unit) <= len(key_unit):
                is_key = False
            else:
                unit = key_unit
                self._since_key = 0
        self._since_key += 1
        self.index += 1
        self._mask = mask.copy()
        self._ref, self._two = _advance(self._ref, not is_key, reference(frame, mask))
        self._crc = crc
        return unit


def _advance(
    refs: NDArray[np.int32] | None, delta: bool, new: NDArray[np.int32]
) -> tuple[NDArray[np.int32], bool]:
    """The references after a unit: (2, H + 2 P, W + 2 P) int32, the frame just coded then
    (after a delta unit) the one before it; and whether that second one is there."""
    out = np.empty((2, *new.shape), np.int32)
    out[0] = new
    if delta and refs is not None:
        out[1] = refs[0]
        return out, True
    out[1] = new
    return out, False


def encode_delta(
    frame: NDArray[np.uint8], mask: NDArray[np.bool_], refs: NDArray[np.int32], two: bool
) -> tuple[bytes, float]:
    """A delta unit's range-coded payload.

    Parameters
    ----------
    frame : (H, W) uint8
    mask : (H, W) bool
        The ROI, the references' too.
    refs : (2, H + 2 P, W + 2 P) int32
        Frames t - 1 and t - 2, padded (:func:`reference`).
    two : bool
        Whether ``refs[1]`` is frame t - 2 (else it is not read).

    Returns
    -------
    bytes
        The payload.
    float
        The share of the ROI's blocks coded intra (near 1 at a scene cut).
    """
    h, w = frame.shape
    p = _PAD
    mask_u8 = mask.astype(np.uint8)
    plane = refs[0].copy()
    inner = plane[p : p + h, p : p + w]
    inner[mask] = frame[mask]
    best = None
    for six in (False, True):  # the interpolation of the smaller sum of absolute residuals
        ups = upsampled(refs, six, mask)
        modes = _grid(mask)
        mvs = np.zeros((*modes.shape, 4), np.int32)
        cost = choose_blocks(plane, refs, ups, two, mask_u8, modes, mvs)
        if best is None or cost < best[0]:
            best = (cost, six, ups, modes, mvs)
    assert best is not None
    _, six, ups, modes, mvs = best
    size = int(mask.sum()) * 2 + 1024
    while True:
        buf = np.zeros(size, np.uint8)
        st = new_encoder()
        model = new_model(MODEL_SIZE)
        encode_bit(st, buf, model, _FILTER, int(six))
        code_blocks(modes.copy(), mvs.copy(), two, False, st, buf, model)
        code_pixels(plane, refs, ups, two, mask_u8, modes, mvs, False, st, buf, model)
        n = finish(st, buf)
        if n <= size:
            coded = modes >= 0
            return buf[:n].tobytes(), float(np.count_nonzero(modes == 0) / coded.sum())
        size = n + 1024


class TemporalDecoder:
    """Decodes units one at a time; starts at any key unit.

    A delta unit is decoded only when this decoder holds its reference (the unit before it,
    decoded, with the checksum the unit names); otherwise, and for any malformed unit, it
    raises :class:`CodecError` and keeps waiting for its reference or the next key unit.

    Parameters
    ----------
    max_pixels : int
        The largest frame a key unit may claim.
    """

    def __init__(self, max_pixels: int = lossless.MAX_PIXELS) -> None:
        self.max_pixels = max_pixels
        self._index = -1
        self._mask: NDArray[np.bool_] | None = None
        self._ref: NDArray[np.int32] | None = None
        self._two = False
        self._crc = 0

    @property
    def synced(self) -> bool:
        """Whether a delta unit following the last decoded one can be decoded."""
        return self._ref is not None

    def decode(self, unit: bytes) -> Decoded:
        """Decode one unit.

        Parameters
        ----------
        unit : bytes
            A unit of :class:`TemporalEncoder`.

        Returns
        -------
        Decoded
            The frame (H, W) uint8 (zero outside the ROI) and its ROI (H, W) bool.

        Raises
        ------
        CodecError
            Not a unit, truncated, corrupt, a checksum mismatch, or a delta unit whose
            reference this decoder does not hold (a lost or refused unit before it; start
            at a key unit).
        """
        if not isinstance(unit, bytes | bytearray | memoryview):
            raise CodecError("a unit must be bytes")
        data = bytes(unit)
        if len(data) < _HEAD.size:
            raise CodecError(f"truncated unit: {len(data)} bytes, the header needs {_HEAD.size}")
        magic, version, kind, index, w, h, ref_crc, crc = _HEAD.unpack_from(data)
        if magic != MAGIC:
            raise CodecError("not a temporal unit (bad magic)")
        if version != VERSION:
            raise CodecError(f"unit version {version} is not supported (this decoder: {VERSION})")
        body = data[_HEAD.size :]
        if kind == KIND_KEY:
            return self._key(body, index, w, h, crc)
        if kind == KIND_DELTA:
            return self._delta(body, index, w, h, ref_crc, crc)
        raise CodecError(f"unknown unit kind {kind}")

    def _key(self, body: bytes, index: int, w: int, h: int, crc: int) -> Decoded:
        if w * h > self.max_pixels:
            raise CodecError(f"frame {w}x{h} exceeds the decoder's limit")
        self._ref = None  # whatever happens next, the old reference is no longer followed
        out = lossless.decode(body, max_pixels=self.max_pixels)
        if out.image.shape != (h, w) or out.image.dtype != np.uint8:
            raise CodecError("corrupt unit: the key frame's size or kind contradicts the header")
        if _crc(out.image, out.mask) != crc:
            raise CodecError("corrupt unit: the key frame fails the unit's checksum")
        self._accept(out, index, crc, False)
        return out

    def _delta(self, body: bytes, index: int, w: int, h: int, ref_crc: int, crc: int) -> Decoded:
        if self._ref is None or self._mask is None:
            raise CodecError(
                f"unit {index} is a delta unit and this decoder holds no reference: "
                "start at a key unit"
            )
        if index != self._index + 1 or ref_crc != self._crc:
            raise CodecError(
                f"unit {index} depends on unit {index - 1}, which this decoder did not decode "
                f"(the last decoded is {self._index}: a unit lost?); waiting for a key unit"
            )
        mask = self._mask
        if (h, w) != mask.shape:
            raise CodecError("corrupt unit: the delta unit's size differs from its reference's")
        if len(body) < 4:
            raise CodecError("truncated unit: the payload length is missing")
        (n,) = struct.unpack_from(">I", body)
        if n != len(body) - 4:
            raise CodecError(f"truncated or corrupt unit: payload {n} bytes, {len(body) - 4} left")
        coded = int(np.count_nonzero(mask))
        floor = min_bytes_read(coded, MODEL_SIZE)
        if n < floor:
            raise CodecError(f"truncated unit: {coded} pixels need at least {floor} bytes")
        payload = np.frombuffer(body, np.uint8, n, 4).copy()
        st = new_decoder(payload)
        model = new_model(MODEL_SIZE)
        six = decode_bit(st, payload, model, _FILTER) != 0
        modes = _grid(mask)
        mvs = np.zeros((*modes.shape, 4), np.int32)
        code_blocks(modes, mvs, self._two, True, st, payload, model)
        plane = np.empty_like(self._ref[0])
        if st[3] == 0:
            ups = upsampled(self._ref, six, mask)
            code_pixels(plane, self._ref, ups, self._two, mask.astype(np.uint8), modes, mvs, True,
                        st, payload, model)  # fmt: skip
        if st[3] >= 1 << 20:
            raise CodecError("corrupt unit: a decoded vector or sample is out of range")
        if st[3] > 0:
            raise CodecError("truncated unit: the payload ends early")
        image = np.zeros((h, w), np.uint8)
        image[mask] = plane[_PAD : _PAD + h, _PAD : _PAD + w][mask]
        if _crc(image, mask) != crc:
            raise CodecError("corrupt unit: the decoded pixels fail the checksum")
        out = Decoded(image, mask)
        self._accept(out, index, crc, True)
        return out

    def _accept(self, out: Decoded, index: int, crc: int, delta: bool) -> None:
        self._index = index
        self._mask = out.mask
        self._ref, self._two = _advance(self._ref, delta, reference(out.image, out.mask))
        self._crc = crc


def encode_sequence(
    frames: Iterable[NDArray[np.uint8]],
    mask: NDArray[np.bool_] | Sequence[NDArray[np.bool_]],
    key_interval: int = 30,
) -> list[bytes]:
    """Code ``frames`` into units.

    Parameters
    ----------
    frames : iterable of (H, W) uint8
    mask : (H, W) bool, or one per frame
        The ROI (a change starts a key unit).
    key_interval : int
        Frames from one key unit to the next (1: intra-only).

    Returns
    -------
    list of bytes
        One unit per frame.
    """
    enc = TemporalEncoder(key_interval)
    units = []
    for i, frame in enumerate(frames):
        m = mask if isinstance(mask, np.ndarray) else mask[i]
        units.append(enc.encode(frame, m))
    return units


def decode_sequence(units: Iterable[bytes]) -> list[NDArray[np.uint8]]:
    """Decode a sequence of units from its first (a key unit).

    Returns
    -------
    list of (H, W) uint8
        The frames, zero outside their ROI.

    Raises
    ------
    CodecError
        At the first unit that cannot be decoded.
    """
    dec = TemporalDecoder()
    return [np.asarray(dec.decode(u).image, np.uint8) for u in units]
