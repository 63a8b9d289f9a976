"""The seed's lossless coder for one sample plane (section 4), compiled with numba.

Per pixel, in raster order, over the pixels of the region of interest only:

1. **Prediction** from already coded pixels: CALIC's gradient-adjusted prediction (GAP,
   the seed's "gradient of previously encoded pixels in x and y") or LOCO-I's median edge
   detector (MED), from W, WW, N, NN, NW, NE, NNE.
2. **Context correction** (the seed's conditional ML estimate of the residual from the W, N,
   NW, NE neighbourhood): a compound context of 8 texture bits (the neighbours and two
   gradients compared with the prediction) and 4 error-energy levels; the mean prediction
   error seen in that context is added to the prediction, and the residual's sign flipped
   when that mean is negative (CALIC's bias cancellation).
3. **Mapping**: the residual folded into ``0 .. maxval`` by the seed's order
   (0, -1, 1, -2, 2 -> 0, 1, 2, 3, 4), the one-sided tail appended where the sample range
   ends.
4. **Coding**: adaptive binary range coding of the mapped symbol: a zero flag, the exponent
   in unary, the mantissa bits, each under contexts of the error energy (8 levels, CALIC's
   thresholds) and an optional per-pixel side context (the luma residual, for chroma).
   Or, the seed's joint coding of four: four consecutive ROI pixels whose symbols are all 0 or
   1 are coded as one 16-letter event (a binary tree of adaptive contexts), with an escape to
   per-symbol coding otherwise.

Pixels outside the ROI are not coded: both sides fill them with the prediction, so the
contexts at the ROI border only ever use pixels the decoder has. Encoder and decoder share
the model's code (:func:`_model_t`, :func:`_predict`, :func:`_commit`); per-symbol coding
(the default) has an encoder and a decoder kernel of its own (:func:`_encode_plane`,
:func:`_decode_plane`) that keep the range coder's state in scalars through the pixel loop
and take the error-energy level from a table; the joint coding of four runs the kernel
that codes through the state array (:func:`_code_plane_joint`). Same output bit for bit.
Measured (issue 17, Zen 5, 512x512 gray images and a 720p ellipse ROI, kernel alone): the
encoder ~10 -> ~13 M samples/s, the decoder unchanged (~13: each decoded bit steers the
next decision, so it is bound by the latency of that chain); of the encoder's time about
half is the model (prediction, contexts, correction update), half the binary decisions
(8-9 per pixel at 4.5 bpp).

:func:`code_plane_seed` is the seed's letter where the default departs from it (named
variants, ``telemed bench lossless``): ``seed-ml`` takes as step 2's estimate the most
probable residual (the mode of an adaptive histogram) in a context of the quantised W, N,
NW, NE differences; ``seed-joint4`` codes four mapped residuals as one symbol over an
alphabet of 8 values per component (the last an escape to the per-symbol code), a full
joint table of 8**4 cells.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec.rangecoder import (
    decode_bit,
    decode_bit_s,
    encode_bit,
    encode_bit_s,
)

PRED_GAP, PRED_MED = 0, 1
#: CALIC's error-energy thresholds (8-bit scale).
ENERGY_THRESHOLDS = np.array([5, 15, 25, 42, 60, 85, 140], np.int64)
N_ENERGY = 8
N_SIDE = 4
MAX_EXP = 18
_BIAS_CONTEXTS = 256 * 4


@numba.njit(cache=True, inline="always")
def texture_bits(  # pragma: no cover - compiled
    w: int, n: int, ww: int, nn: int, nw: int, ne: int, p: int
) -> int:
    """The 8 texture bits of a context: which of N, W, NW, NE, NN, WW and the two linear
    extrapolations 2N - NN, 2W - WW lie below the prediction ``p`` (CALIC)."""
    t = 0
    if n < p:
        t |= 1
    if w < p:
        t |= 2
    if nw < p:
        t |= 4
    if ne < p:
        t |= 8
    if nn < p:
        t |= 16
    if ww < p:
        t |= 32
    if 2 * n - nn < p:
        t |= 64
    if 2 * w - ww < p:
        t |= 128
    return t


@numba.njit(cache=True, inline="always")
def _predict(  # pragma: no cover - compiled
    r: NDArray[np.int32], y: int, x: int, width: int, mid: int, pred: int, scale: int
) -> tuple[int, int, int]:
    """(prediction, texture bits, energy without the error term) at (y, x)."""
    if x >= 1:
        w = r[y, x - 1]
    elif y >= 1:
        w = r[y - 1, x]
    else:
        w = mid
    n = r[y - 1, x] if y >= 1 else w
    ww = r[y, x - 2] if x >= 2 else w
    nn = r[y - 2, x] if y >= 2 else n
    nw = r[y - 1, x - 1] if (y >= 1 and x >= 1) else n
    ne = r[y - 1, x + 1] if (y >= 1 and x + 1 < width) else n
    nne = r[y - 2, x + 1] if (y >= 2 and x + 1 < width) else ne
    dh = abs(w - ww) + abs(n - nw) + abs(n - ne)
    dv = abs(w - nw) + abs(n - nn) + abs(ne - nne)
    if pred == PRED_MED:
        if nw >= max(w, n):
            p = min(w, n)
        elif nw <= min(w, n):
            p = max(w, n)
        else:
            p = w + n - nw
    else:
        diff = dv - dh
        t80, t32, t8 = 80 * scale, 32 * scale, 8 * scale
        if diff > t80:
            p = w
        elif diff < -t80:
            p = n
        else:
            p2 = 2 * (w + n) + (ne - nw)  # 4 x ((W + N) / 2 + (NE - NW) / 4)
            if diff > t32:
                p2 = (p2 + 4 * w) >> 1
            elif diff > t8:
                p2 = (3 * p2 + 4 * w) >> 2
            elif diff < -t32:
                p2 = (p2 + 4 * n) >> 1
            elif diff < -t8:
                p2 = (3 * p2 + 4 * n) >> 2
            p = (p2 + 2) >> 2
    return p, texture_bits(w, n, ww, nn, nw, ne, p), dh + dv


@numba.njit(cache=True, inline="always")
def _energy_level(delta: int, thresholds: NDArray[np.int64]) -> int:  # pragma: no cover
    q = 0
    while q < thresholds.shape[0] and delta >= thresholds[q]:
        q += 1
    return q


@numba.njit(cache=True, inline="always")
def _map(e: int, xt: int, maxval: int, flip: bool) -> int:  # pragma: no cover
    lo, hi = -xt, maxval - xt
    if flip:
        e, lo, hi = -e, -hi, -lo
    t = min(-lo, hi)
    a = abs(e)
    if a <= t:
        return 2 * a - 1 if e < 0 else 2 * a
    return t + a


@numba.njit(cache=True, inline="always")
def _unmap(m: int, xt: int, maxval: int, flip: bool) -> int:  # pragma: no cover
    lo, hi = -xt, maxval - xt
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


# Model layout (binary contexts): zero flags [q][zero-run bit], exponent bits [q][i],
# mantissa heads [q][e][j][prefix] (the first two mantissa bits), mantissa tails [e][j],
# joint-of-four escape flags [q], joint-of-four ternary tree [q][node][decision].
_NQ = N_ENERGY * N_SIDE
_ZERO = 0
_EXP = _ZERO + _NQ * 2
_HEAD = _EXP + _NQ * MAX_EXP
_TAIL = _HEAD + _NQ * MAX_EXP * 4
_JFLAG = _TAIL + MAX_EXP * MAX_EXP
_JTREE = _JFLAG + _NQ
MODEL_SIZE = _JTREE + _NQ * 80
#: First node index of each depth of the ternary tree over four digits (1 + 3 + 9 + 27).
_DEPTH_OFFSET = np.array([0, 1, 4, 13], np.int64)


def model_size() -> int:
    """Number of binary contexts :func:`code_plane` uses."""
    return MODEL_SIZE


@numba.njit(cache=True, inline="always")
def _code_symbol(  # pragma: no cover - compiled
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    decode: bool,
    m: int,
    q: int,
    qz: int,
    emax: int,
) -> int:
    """Code (or decode, when ``decode``) one mapped symbol; ``q`` the entropy context,
    ``qz`` the zero flag's context."""
    if decode:
        if decode_bit(st, buf, model, _ZERO + qz) == 0:
            return 0
        e = 0
        while e < emax and decode_bit(st, buf, model, _EXP + q * MAX_EXP + e):
            e += 1
        v = 1
        for j in range(e):
            if j < 2:
                ctx = _HEAD + ((q * MAX_EXP + e) * 2 + j) * 2 + (v & 1 if j == 1 else 0)
            else:
                ctx = _TAIL + e * MAX_EXP + j
            v = (v << 1) | decode_bit(st, buf, model, ctx)
        return v
    if m == 0:
        encode_bit(st, buf, model, _ZERO + qz, 0)
        return 0
    encode_bit(st, buf, model, _ZERO + qz, 1)
    e = 0
    while (m >> (e + 1)) != 0:
        e += 1
    for i in range(e):
        encode_bit(st, buf, model, _EXP + q * MAX_EXP + i, 1)
    if e < emax:
        encode_bit(st, buf, model, _EXP + q * MAX_EXP + e, 0)
    v = 1
    for j in range(e):
        bit = (m >> (e - 1 - j)) & 1
        if j < 2:
            ctx = _HEAD + ((q * MAX_EXP + e) * 2 + j) * 2 + (v & 1 if j == 1 else 0)
        else:
            ctx = _TAIL + e * MAX_EXP + j
        encode_bit(st, buf, model, ctx, bit)
        v = (v << 1) | bit
    return m


@numba.njit(cache=True, inline="always")
def _code_digit(  # pragma: no cover - compiled
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    decode: bool,
    digit: int,
    base: int,
) -> int:
    """A ternary digit 0/1/2 as two binary decisions at contexts ``base``, ``base + 1``."""
    if decode:
        if decode_bit(st, buf, model, base) == 0:
            return 0
        return 1 + decode_bit(st, buf, model, base + 1)
    encode_bit(st, buf, model, base, 0 if digit == 0 else 1)
    if digit > 0:
        encode_bit(st, buf, model, base + 1, digit - 1)
    return digit


@numba.njit(cache=True, inline="always")
def _model(  # pragma: no cover - compiled
    r: NDArray[np.int32],
    y: int,
    x: int,
    width: int,
    mid: int,
    pred: int,
    scale: int,
    thresholds: NDArray[np.int64],
    bias: bool,
    bias_sum: NDArray[np.int64],
    bias_n: NDArray[np.int64],
    maxval: int,
    ew: int,
    side: int,
) -> tuple[int, int, int, bool, int, int]:
    """(prediction, corrected prediction, bias context, flip, entropy ctx, zero ctx)."""
    p, texture, grad = _predict(r, y, x, width, mid, pred, scale)
    q_energy = _energy_level(grad + 2 * abs(ew), thresholds)
    c = texture * 4 + (q_energy >> 1)
    xt = p
    flip = False
    if bias and bias_n[c] > 0:
        s = bias_sum[c]
        n = bias_n[c]
        xt = p + (2 * s + n) // (2 * n)
        flip = s < 0
    xt = min(max(xt, 0), maxval)
    q = q_energy + N_ENERGY * side
    qz = q * 2 + (1 if (q_energy == 0 and ew == 0) else 0)
    return p, xt, c, flip, q, qz


@numba.njit(cache=True, nogil=True)
def _energy_table(maxval: int) -> tuple[int, NDArray[np.uint8], int, int]:  # pragma: no cover
    """(sample scale, error-energy level of every energy ``0 .. last``, ``last``, largest
    exponent): :func:`_energy_level` as a table (energies above ``last`` are level 7)."""
    scale = max(1, (maxval + 1) >> 8)
    thresholds = ENERGY_THRESHOLDS * scale
    last = thresholds[-1]
    table = np.zeros(last + 1, np.uint8)
    for d in range(last + 1):
        table[d] = _energy_level(d, thresholds)
    emax = 0
    while (maxval >> (emax + 1)) != 0:
        emax += 1
    return scale, table, last, emax


@numba.njit(cache=True, inline="always")
def _model_t(  # pragma: no cover - compiled
    r: NDArray[np.int32],
    y: int,
    x: int,
    width: int,
    mid: int,
    pred: int,
    scale: int,
    table: NDArray[np.uint8],
    last: int,
    bias: bool,
    bias_sum: NDArray[np.int64],
    bias_n: NDArray[np.int64],
    maxval: int,
    ew: int,
    side: int,
) -> tuple[int, int, int, bool, int, int]:
    """:func:`_model` with the energy level from :func:`_energy_table`'s table."""
    p, texture, grad = _predict(r, y, x, width, mid, pred, scale)
    q_energy = int(table[min(grad + 2 * abs(ew), last)])
    c = texture * 4 + (q_energy >> 1)
    xt = p
    flip = False
    if bias and bias_n[c] > 0:
        s = bias_sum[c]
        n = bias_n[c]
        xt = p + (2 * s + n) // (2 * n)
        flip = s < 0
    xt = min(max(xt, 0), maxval)
    q = q_energy + N_ENERGY * side
    qz = q * 2 + (1 if (q_energy == 0 and ew == 0) else 0)
    return p, xt, c, flip, q, qz


@numba.njit(cache=True, nogil=True)
def _encode_plane(  # noqa: PLR0913, PLR0912, PLR0915  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    mask: NDArray[np.uint8],
    side: NDArray[np.uint8],
    maxval: int,
    pred: int,
    bias: bool,
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    residual_level: NDArray[np.uint8],
) -> None:
    """:func:`code_plane`'s encoder, per-symbol coding: the range coder's state in scalars
    (:func:`~shared.codec.rangecoder.encode_bit_s`) through the pixel loop, ``st`` read at
    the start and written back at the end; :func:`_code_symbol`'s decisions written out."""
    h, w = plane.shape
    scale, table, last, emax = _energy_table(maxval)
    mid = (maxval + 1) >> 1
    bias_sum = np.zeros(_BIAS_CONTEXTS, np.int64)
    bias_n = np.zeros(_BIAS_CONTEXTS, np.int64)
    r = np.full((h, w), mid, np.int32)
    lo, hi, rows = _span(mask, False)
    low, rng, cache, csize, pos = st[0], st[1], st[2], st[3], st[4]
    for y in range(rows):
        ew = 0  # the residual at W (0 at the row start and after an uncoded pixel)
        for x in range(lo[y], hi[y] + 1):
            if mask[y, x] == 0:
                p, _, _ = _predict(r, y, x, w, mid, pred, scale)
                r[y, x] = p
                residual_level[y, x] = 0
                ew = 0
                continue
            p, xt, c, flip, q, qz = _model_t(
                r, y, x, w, mid, pred, scale, table, last, bias, bias_sum, bias_n, maxval, ew,
                side[y, x],
            )  # fmt: skip
            value = plane[y, x]
            m = _map(value - xt, xt, maxval, flip)
            if m == 0:
                low, rng, cache, csize, pos = encode_bit_s(
                    low, rng, cache, csize, pos, buf, model, _ZERO + qz, 0
                )
            else:
                low, rng, cache, csize, pos = encode_bit_s(
                    low, rng, cache, csize, pos, buf, model, _ZERO + qz, 1
                )
                e = 0
                while (m >> (e + 1)) != 0:
                    e += 1
                base = _EXP + q * MAX_EXP
                for i in range(e):
                    low, rng, cache, csize, pos = encode_bit_s(
                        low, rng, cache, csize, pos, buf, model, base + i, 1
                    )
                if e < emax:
                    low, rng, cache, csize, pos = encode_bit_s(
                        low, rng, cache, csize, pos, buf, model, base + e, 0
                    )
                if e >= 1:  # mantissa: two head bits (the second under the first), the tail
                    head = _HEAD + (q * MAX_EXP + e) * 4
                    b0 = (m >> (e - 1)) & 1
                    low, rng, cache, csize, pos = encode_bit_s(
                        low, rng, cache, csize, pos, buf, model, head, b0
                    )
                    if e >= 2:
                        low, rng, cache, csize, pos = encode_bit_s(
                            low, rng, cache, csize, pos, buf, model, head + 2 + b0,
                            (m >> (e - 2)) & 1,
                        )  # fmt: skip
                        tail = _TAIL + e * MAX_EXP
                        for j in range(2, e):
                            low, rng, cache, csize, pos = encode_bit_s(
                                low, rng, cache, csize, pos, buf, model, tail + j,
                                (m >> (e - 1 - j)) & 1,
                            )  # fmt: skip
            ew = _commit(r, y, x, value, p, xt, c, bias, bias_sum, bias_n, scale, residual_level)
    st[0], st[1], st[2], st[3], st[4] = low, rng, cache, csize, pos


@numba.njit(cache=True, nogil=True)
def _decode_plane(  # noqa: PLR0913, PLR0912, PLR0915  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    mask: NDArray[np.uint8],
    side: NDArray[np.uint8],
    maxval: int,
    pred: int,
    bias: bool,
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    residual_level: NDArray[np.uint8],
) -> None:
    """:func:`code_plane`'s decoder, per-symbol coding: the inverse of
    :func:`_encode_plane`, the state in scalars (:func:`~shared.codec.rangecoder.
    decode_bit_s`)."""
    h, w = plane.shape
    scale, table, last, emax = _energy_table(maxval)
    mid = (maxval + 1) >> 1
    bias_sum = np.zeros(_BIAS_CONTEXTS, np.int64)
    bias_n = np.zeros(_BIAS_CONTEXTS, np.int64)
    r = np.full((h, w), mid, np.int32)
    code, rng, pos, over = st[0], st[1], st[2], st[3]
    for y in range(h):
        if over != 0:  # ran off the end of the data (or a sample out of range): stop early
            st[0], st[1], st[2], st[3] = code, rng, pos, over
            return
        ew = 0
        for x in range(w):
            if mask[y, x] == 0:
                p, _, _ = _predict(r, y, x, w, mid, pred, scale)
                r[y, x] = p
                residual_level[y, x] = 0
                ew = 0
                continue
            p, xt, c, flip, q, qz = _model_t(
                r, y, x, w, mid, pred, scale, table, last, bias, bias_sum, bias_n, maxval, ew,
                side[y, x],
            )  # fmt: skip
            bit, code, rng, pos, over = decode_bit_s(code, rng, pos, over, buf, model, _ZERO + qz)
            m = 0
            if bit:
                e = 0
                base = _EXP + q * MAX_EXP
                while e < emax:
                    bit, code, rng, pos, over = decode_bit_s(
                        code, rng, pos, over, buf, model, base + e
                    )
                    if bit == 0:
                        break
                    e += 1
                m = 1
                if e >= 1:
                    head = _HEAD + (q * MAX_EXP + e) * 4
                    b0, code, rng, pos, over = decode_bit_s(code, rng, pos, over, buf, model, head)
                    m = 2 | b0
                    if e >= 2:
                        bit, code, rng, pos, over = decode_bit_s(
                            code, rng, pos, over, buf, model, head + 2 + b0
                        )
                        m = (m << 1) | bit
                        tail = _TAIL + e * MAX_EXP
                        for j in range(2, e):
                            bit, code, rng, pos, over = decode_bit_s(
                                code, rng, pos, over, buf, model, tail + j
                            )
                            m = (m << 1) | bit
            value = _unmap(m, xt, maxval, flip)
            if value < 0 or value > maxval:  # only a corrupt stream gets here
                value = min(max(value, 0), maxval)
                over += 1 << 20  # flag: the caller reports a corrupt stream
            ew = _commit(r, y, x, value, p, xt, c, bias, bias_sum, bias_n, scale, residual_level)
    st[0], st[1], st[2], st[3] = code, rng, pos, over
    for y in range(h):
        for x in range(w):
            plane[y, x] = r[y, x]


@numba.njit(cache=True, nogil=True)  # threads code planes side by side
def code_plane(  # noqa: PLR0913  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    mask: NDArray[np.uint8],
    side: NDArray[np.uint8],
    maxval: int,
    pred: int,
    bias: bool,
    joint: bool,
    decode: bool,
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    residual_level: NDArray[np.uint8],
) -> None:
    """Encode ``plane`` (or decode into it) over ``mask``.

    Parameters
    ----------
    plane : (H, W) int32
        Samples 0..maxval (encoding); filled in (decoding; outside the mask: predictions).
    mask : (H, W) uint8
        1 where the sample is coded.
    side : (H, W) uint8
        A side context 0..3 per pixel (the luma residual level, for chroma), else zeros.
    maxval : int
        Largest sample value (255, 510 for RCT chroma, 65535).
    pred, bias, joint : the variant (:data:`PRED_GAP`/:data:`PRED_MED`, context
        correction on/off, joint coding of four on/off).
    decode : bool
        Decode from ``buf`` instead of encoding into it.
    st, buf : range coder state and buffer.
    model : the binary model (:func:`model_size` contexts).
    residual_level : (H, W) uint8, output
        Each coded pixel's residual magnitude level 0..3 (a side context for later planes).

    Notes
    -----
    Per-symbol coding (``joint`` off, the default) runs :func:`_encode_plane` /
    :func:`_decode_plane`, the joint coding of four :func:`_code_plane_joint`: the same
    model, the same output bit for bit.
    """
    if joint:
        _code_plane_joint(
            plane, mask, side, maxval, pred, bias, joint, decode, st, buf, model, residual_level
        )
    elif decode:
        _decode_plane(plane, mask, side, maxval, pred, bias, st, buf, model, residual_level)
    else:
        _encode_plane(plane, mask, side, maxval, pred, bias, st, buf, model, residual_level)


@numba.njit(cache=True, nogil=True)
def _code_plane_joint(  # noqa: PLR0913, PLR0912, PLR0915  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    mask: NDArray[np.uint8],
    side: NDArray[np.uint8],
    maxval: int,
    pred: int,
    bias: bool,
    joint: bool,
    decode: bool,
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    residual_level: NDArray[np.uint8],
) -> None:
    """:func:`code_plane` with any variant (the arguments as its); it runs the joint coding
    of four (``joint``), with the coder's state in ``st`` through every bit."""
    h, w = plane.shape
    scale = max(1, (maxval + 1) >> 8)
    thresholds = ENERGY_THRESHOLDS * scale
    mid = (maxval + 1) >> 1
    emax = 0
    while (maxval >> (emax + 1)) != 0:
        emax += 1
    bias_sum = np.zeros(_BIAS_CONTEXTS, np.int64)
    bias_n = np.zeros(_BIAS_CONTEXTS, np.int64)
    r = np.full((h, w), mid, np.int32)
    gm = np.zeros(4, np.int64)
    gq = np.zeros(4, np.int64)
    gqz = np.zeros(4, np.int64)
    lo, hi, rows = _span(mask, decode)
    for y in range(rows):
        if decode and st[3] != 0:
            return  # ran off the end of the data (or a sample out of range): stop early
        ew = 0  # the residual at W (0 at the row start and after an uncoded pixel)
        x = lo[y]
        stop = hi[y] + 1
        while x < stop:
            if mask[y, x] == 0:
                p, _, _ = _predict(r, y, x, w, mid, pred, scale)
                r[y, x] = p
                residual_level[y, x] = 0
                ew = 0
                x += 1
                continue
            group = joint and x + 3 < w and mask[y, x + 1] and mask[y, x + 2] and mask[y, x + 3]
            count = 4 if group else 1
            small = False
            if group and not decode:
                # The encoder models the four pixels first (the model sees the true values,
                # exactly as the decoder will after decoding them), then codes.
                ew0 = ew
                for k in range(4):
                    xk = x + k
                    p, xt, c, flip, q, qz = _model(
                        r, y, xk, w, mid, pred, scale, thresholds, bias, bias_sum, bias_n,
                        maxval, ew0, side[y, xk],
                    )  # fmt: skip
                    value = plane[y, xk]
                    gm[k] = _map(value - xt, xt, maxval, flip)
                    gq[k] = q
                    gqz[k] = qz
                    ew0 = _commit(
                        r, y, xk, value, p, xt, c, bias, bias_sum, bias_n, scale, residual_level
                    )
                small = gm[0] <= 2 and gm[1] <= 2 and gm[2] <= 2 and gm[3] <= 2
                encode_bit(st, buf, model, _JFLAG + gq[0], 0 if small else 1)
                if small:
                    prefix = 0
                    for k in range(4):
                        base = _JTREE + (gq[0] * 40 + _DEPTH_OFFSET[k] + prefix) * 2
                        _code_digit(st, buf, model, False, gm[k], base)
                        prefix = prefix * 3 + gm[k]
                else:
                    for k in range(4):
                        _code_symbol(st, buf, model, False, gm[k], gq[k], gqz[k], emax)
                ew = ew0
                x += 4
                continue
            for k in range(count):
                xk = x + k
                p, xt, c, flip, q, qz = _model(
                    r, y, xk, w, mid, pred, scale, thresholds, bias, bias_sum, bias_n,
                    maxval, ew, side[y, xk],
                )  # fmt: skip
                if group and k == 0:  # decoding a group: its escape flag and tree first
                    small = decode_bit(st, buf, model, _JFLAG + q) == 0
                    if small:
                        prefix = 0
                        for kk in range(4):
                            base = _JTREE + (q * 40 + _DEPTH_OFFSET[kk] + prefix) * 2
                            gm[kk] = _code_digit(st, buf, model, True, 0, base)
                            prefix = prefix * 3 + gm[kk]
                if group and small:
                    value = _unmap(gm[k], xt, maxval, flip)
                elif decode:
                    m = _code_symbol(st, buf, model, True, 0, q, qz, emax)
                    value = _unmap(m, xt, maxval, flip)
                else:
                    value = plane[y, xk]
                    m = _map(value - xt, xt, maxval, flip)
                    _code_symbol(st, buf, model, False, m, q, qz, emax)
                if value < 0 or value > maxval:  # only a corrupt stream gets here
                    value = min(max(value, 0), maxval)
                    st[3] += 1 << 20  # flag: the caller reports a corrupt stream
                ew = _commit(
                    r, y, xk, value, p, xt, c, bias, bias_sum, bias_n, scale, residual_level
                )
            x += count
    if decode:
        for y in range(h):
            for x in range(w):
                plane[y, x] = r[y, x]


@numba.njit(cache=True)
def _span(  # pragma: no cover - compiled
    mask: NDArray[np.uint8], decode: bool
) -> tuple[NDArray[np.int64], NDArray[np.int64], int]:
    """The columns ``lo[y] .. hi[y]`` of each row, and the rows ``0 .. rows - 1``, whose
    predictions the encoder must compute (the decoder: all of them, the plane it returns
    holds the predictions outside the mask).

    Outside the mask a pixel holds its prediction, a function of W, WW, N, NN, NW, NE and
    NNE. A pixel none of whose neighbours differs from ``mid`` predicts ``mid`` itself (GAP
    and MED of a constant are that constant, edges included), so left of ``lo[y] =
    min(first coded x of row y, lo[y-1] - 1, lo[y-2] - 1)`` every pixel is ``mid``: the
    ROI's influence spreads one column left per row (NE, NNE) and rightwards along the row
    (W). Right of ``hi[y] = max(last coded x of row y, hi[y+1] + 1, hi[y+2] + 1)`` and below
    the last coded row no pixel is read by a coded one. The encoder's output is the same as
    when it visits every pixel."""
    h, w = mask.shape
    lo = np.zeros(h, np.int64)
    hi = np.full(h, w - 1, np.int64)
    if decode:
        return lo, hi, h
    first = np.full(h, w, np.int64)
    last = np.full(h, -1, np.int64)
    rows = 0
    for y in range(h):
        for x in range(w):
            if mask[y, x]:
                first[y] = x
                break
        if first[y] < w:
            rows = y + 1
            for x in range(w - 1, -1, -1):
                if mask[y, x]:
                    last[y] = x
                    break
    for y in range(h):
        left = first[y]
        if y >= 1:
            left = min(left, lo[y - 1] - 1)
        if y >= 2:
            left = min(left, lo[y - 2] - 1)
        lo[y] = max(left, 0)
    for y in range(rows - 1, -1, -1):
        right = last[y]
        if y + 1 < rows:
            right = max(right, hi[y + 1] + 1)
        if y + 2 < rows:
            right = max(right, hi[y + 2] + 1)
        hi[y] = min(right, w - 1)
    return lo, hi, rows


@numba.njit(cache=True, inline="always")
def _commit(  # pragma: no cover - compiled
    r: NDArray[np.int32],
    y: int,
    x: int,
    value: int,
    p: int,
    xt: int,
    c: int,
    bias: bool,
    bias_sum: NDArray[np.int64],
    bias_n: NDArray[np.int64],
    scale: int,
    residual_level: NDArray[np.uint8],
) -> int:
    """Store a coded pixel and update the model; returns its residual (the next ``ew``)."""
    r[y, x] = value
    err = value - xt
    a = abs(err)
    residual_level[y, x] = 0 if a == 0 else (1 if a <= scale else (2 if a <= 4 * scale else 3))
    if bias:
        bias_sum[c] += value - p
        bias_n[c] += 1
        if bias_n[c] >= 255:
            bias_sum[c] >>= 1
            bias_n[c] >>= 1
    return err


@numba.njit(cache=True, nogil=True)  # threads code planes side by side
def residual_bits(  # pragma: no cover - compiled
    plane: NDArray[np.int32], mask: NDArray[np.uint8], maxval: int, pred: int
) -> float:
    """Zeroth-order entropy (bits) of the ROI's prediction residuals under ``pred`` (no
    context modelling): a quick stand-in for the coder's output size, which the encoder uses
    to choose the predictor and between samples and value indices."""
    h, w = plane.shape
    counts = np.zeros(2 * maxval + 1, np.int64)
    total = 0
    scale = max(1, (maxval + 1) >> 8)
    mid = (maxval + 1) >> 1
    for y in range(h):
        for x in range(w):
            if mask[y, x] == 0:
                continue
            p, _, _ = _predict(plane, y, x, w, mid, pred, scale)
            p = min(max(p, 0), maxval)  # GAP may overshoot the sample range
            counts[plane[y, x] - p + maxval] += 1
            total += 1
    bits = 0.0
    for c in counts:
        if c > 0:
            bits -= c * np.log2(c / total)
    return bits


@numba.njit(cache=True, nogil=True)  # threads code planes side by side
def residual_bits_both(  # pragma: no cover - compiled
    plane: NDArray[np.int32], mask: NDArray[np.uint8], maxval: int
) -> tuple[float, float]:
    """:func:`residual_bits` under GAP and under MED, ``(gap, med)``, in one pass over the
    plane (the same counts, the same sums: equal to the two calls bit for bit, in ~60 % of
    their time)."""
    h, w = plane.shape
    counts_gap = np.zeros(2 * maxval + 1, np.int64)
    counts_med = np.zeros(2 * maxval + 1, np.int64)
    total = 0
    scale = max(1, (maxval + 1) >> 8)
    mid = (maxval + 1) >> 1
    for y in range(h):
        for x in range(w):
            if mask[y, x] == 0:
                continue
            v = plane[y, x] + maxval
            p, _, _ = _predict(plane, y, x, w, mid, PRED_GAP, scale)
            counts_gap[v - min(max(p, 0), maxval)] += 1
            p, _, _ = _predict(plane, y, x, w, mid, PRED_MED, scale)
            counts_med[v - min(max(p, 0), maxval)] += 1
            total += 1
    gap = 0.0
    for c in counts_gap:
        if c > 0:
            gap -= c * np.log2(c / total)
    med = 0.0
    for c in counts_med:
        if c > 0:
            med -= c * np.log2(c / total)
    return gap, med


# --- The seed's letter (``seed-ml``, ``seed-joint4``): a kernel of its own, so the default
# kernel above stays as it is (its output and speed).
#
# ``seed-ml``: the residual estimate is the most probable residual (the mode of an adaptive
# histogram) in a context of the quantised differences of the four neighbours W, N, NW, NE
# (JPEG-LS's three gradients NE - N, N - NW, NW - W, 9 levels each, sign-merged: 365
# contexts), not the mean error of CALIC's texture contexts.
#
# ``seed-joint4``: four consecutive ROI pixels are one symbol over the alphabet 0 .. JA - 1
# per component (JA - 1 an escape, "JA - 1 or more", the rest coded after the symbol by the
# per-symbol coder): a full joint distribution over JA**4 values, as a chain of adaptive
# conditionals (each component's truncated-unary tree under the components before it).

#: JPEG-LS's gradient thresholds (8-bit scale; times the sample scale for deeper planes).
ML_T1, ML_T2, ML_T3 = 3, 7, 21
#: Histogram bins per context: residuals -ML_RANGE .. ML_RANGE (in units of the sample scale);
#: a residual outside is not counted (it would make the end bin the mode of busy contexts).
ML_RANGE = 15
ML_BINS = 2 * ML_RANGE + 1
#: Contexts: 9 x 9 x 9 (only the 365 sign-merged ones are visited).
ML_CONTEXTS = 729
#: A context's histogram is halved when its count reaches this (the estimate adapts).
ML_LIMIT = 4096
#: Per-component alphabet of the joint symbol: 0 .. JA - 2 exact, JA - 1 the escape (a
#: joint table of JA**4 = 4096 cells per class; measured on six classic gray images: the
#: smaller the alphabet the smaller the output, JA = 2 +0.1 %, 3 +0.3 %, 4 +0.6 %, 8 +2.7 %,
#: 16 +8 % over the default per-symbol coder).
JA = 8
#: Joint-symbol context classes: the first pixel's error-energy level, halved (4 classes;
#: measured: 8 classes or 1 code larger, the 4095 contexts of a class learn slowly).
JQ = 4
#: Prefixes of the chain (1 + JA + JA**2 + JA**3) and binary contexts per class.
_J_PREFIXES = (JA**4 - 1) // (JA - 1)
_J_PER_CLASS = _J_PREFIXES * (JA - 1)
_J_DEPTH = np.array([0, 1, 1 + JA, 1 + JA + JA * JA], np.int64)
_SEED_JOINT = MODEL_SIZE
SEED_MODEL_SIZE = MODEL_SIZE + JQ * _J_PER_CLASS
#: Contexts at which every coded pixel of the seed kernel has, per four pixels at least,
#: one decision: a group's first decision (one of the JQ roots) or a single's zero flag.
SEED_FIRST_CONTEXTS = JQ + _NQ * 2


def seed_model_size(joint: bool) -> int:
    """Number of binary contexts :func:`code_plane_seed` uses (``joint``: seed-joint4)."""
    return SEED_MODEL_SIZE if joint else MODEL_SIZE


@numba.njit(cache=True, inline="always")
def _gradient_level(d: int, scale: int) -> int:  # pragma: no cover - compiled
    """JPEG-LS's quantisation of a neighbour difference to -4 .. 4."""
    a = abs(d)
    if a == 0:
        q = 0
    elif a < ML_T1 * scale:
        q = 1
    elif a < ML_T2 * scale:
        q = 2
    elif a < ML_T3 * scale:
        q = 3
    else:
        q = 4
    return -q if d < 0 else q


@numba.njit(cache=True, inline="always")
def _ml_context(  # pragma: no cover - compiled
    r: NDArray[np.int32], y: int, x: int, width: int, mid: int, scale: int
) -> tuple[int, int]:
    """(context 0..728, sign +-1) of the quantised (W, N, NW, NE) differences at (y, x),
    the edges as :func:`_predict` takes them."""
    if x >= 1:
        w = r[y, x - 1]
    elif y >= 1:
        w = r[y - 1, x]
    else:
        w = mid
    n = r[y - 1, x] if y >= 1 else w
    nw = r[y - 1, x - 1] if (y >= 1 and x >= 1) else n
    ne = r[y - 1, x + 1] if (y >= 1 and x + 1 < width) else n
    q1 = _gradient_level(ne - n, scale)
    q2 = _gradient_level(n - nw, scale)
    q3 = _gradient_level(nw - w, scale)
    sign = 1
    if q1 < 0 or (q1 == 0 and (q2 < 0 or (q2 == 0 and q3 < 0))):
        q1, q2, q3, sign = -q1, -q2, -q3, -1
    return ((q1 + 4) * 9 + q2 + 4) * 9 + q3 + 4, sign


@numba.njit(cache=True, inline="always")
def _ml_update(  # pragma: no cover - compiled
    hist: NDArray[np.int32],
    mode: NDArray[np.int32],
    total: NDArray[np.int32],
    ctx: int,
    e: int,
    scale: int,
) -> None:
    """Count residual ``e`` (sign-merged) in context ``ctx``'s histogram; keep its mode."""
    b = (e + (scale >> 1)) // scale
    if b < -ML_RANGE or b > ML_RANGE:
        return
    i = b + ML_RANGE
    base = ctx * ML_BINS
    hist[base + i] += 1
    if hist[base + i] > hist[base + mode[ctx]]:
        mode[ctx] = i
    total[ctx] += 1
    if total[ctx] >= ML_LIMIT:  # halving keeps the order of the counts: the mode stays one
        t = 0
        for j in range(ML_BINS):
            hist[base + j] >>= 1
            t += hist[base + j]
        total[ctx] = t


@numba.njit(cache=True, inline="always")
def _seed_model(  # pragma: no cover - compiled
    r: NDArray[np.int32],
    y: int,
    x: int,
    width: int,
    mid: int,
    pred: int,
    scale: int,
    thresholds: NDArray[np.int64],
    ml: bool,
    bias: bool,
    bias_sum: NDArray[np.int64],
    bias_n: NDArray[np.int64],
    mode: NDArray[np.int32],
    maxval: int,
    ew: int,
    side: int,
) -> tuple[int, int, int, int, bool, int, int]:
    """(prediction, corrected prediction, bias context, ML context, flip, entropy ctx, zero
    ctx): :func:`_model`, or with ``ml`` the mode of the (W, N, NW, NE) context's
    histogram as the residual estimate."""
    if not ml:
        p, xt, c, flip, q, qz = _model(
            r, y, x, width, mid, pred, scale, thresholds, bias, bias_sum, bias_n, maxval, ew,
            side,
        )  # fmt: skip
        return p, xt, c, 0, flip, q, qz
    p, _, grad = _predict(r, y, x, width, mid, pred, scale)
    q_energy = _energy_level(grad + 2 * abs(ew), thresholds)
    hc, sign = _ml_context(r, y, x, width, mid, scale)
    xt = p + sign * (mode[hc] - ML_RANGE) * scale
    xt = min(max(xt, 0), maxval)
    q = q_energy + N_ENERGY * side
    qz = q * 2 + (1 if (q_energy == 0 and ew == 0) else 0)
    return p, xt, 0, hc, sign < 0, q, qz


@numba.njit(cache=True, inline="always")
def _code_joint(  # pragma: no cover - compiled
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    decode: bool,
    digits: NDArray[np.int64],
    qj: int,
) -> None:
    """Code (or decode into ``digits``) the joint symbol of four components 0 .. JA - 1 in
    class ``qj``: each component's truncated unary under the components before it."""
    prefix = 0
    for k in range(4):
        base = _SEED_JOINT + qj * _J_PER_CLASS + (_J_DEPTH[k] + prefix) * (JA - 1)
        if decode:
            d = 0
            while d < JA - 1 and decode_bit(st, buf, model, base + d):
                d += 1
            digits[k] = d
        else:
            d = digits[k]
            for i in range(min(d + 1, JA - 1)):
                encode_bit(st, buf, model, base + i, 1 if i < d else 0)
        prefix = prefix * JA + d


@numba.njit(cache=True, nogil=True)  # threads code planes side by side
def code_plane_seed(  # noqa: PLR0913, PLR0912, PLR0915  # pragma: no cover - compiled
    plane: NDArray[np.int32],
    mask: NDArray[np.uint8],
    side: NDArray[np.uint8],
    maxval: int,
    pred: int,
    bias: bool,
    ml: bool,
    joint: bool,
    decode: bool,
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    residual_level: NDArray[np.uint8],
) -> None:
    """:func:`code_plane` at the seed's letter: ``ml`` (seed-ml) the residual estimate the
    mode of the (W, N, NW, NE) context's histogram (else the mean correction, ``bias``),
    ``joint`` (seed-joint4) four pixels as one symbol over the full alphabet (JA per
    component, escape beyond). The model: :func:`seed_model_size` contexts; the other
    arguments as :func:`code_plane`'s.
    """
    h, w = plane.shape
    scale = max(1, (maxval + 1) >> 8)
    thresholds = ENERGY_THRESHOLDS * scale
    mid = (maxval + 1) >> 1
    emax = 0
    while (maxval >> (emax + 1)) != 0:
        emax += 1
    bias_sum = np.zeros(_BIAS_CONTEXTS, np.int64)
    bias_n = np.zeros(_BIAS_CONTEXTS, np.int64)
    hist = np.zeros(ML_CONTEXTS * ML_BINS, np.int32)
    mode = np.full(ML_CONTEXTS, ML_RANGE, np.int32)
    total = np.zeros(ML_CONTEXTS, np.int32)
    r = np.full((h, w), mid, np.int32)
    gm = np.zeros(4, np.int64)
    gd = np.zeros(4, np.int64)
    gq = np.zeros(4, np.int64)
    gqz = np.zeros(4, np.int64)
    lo, hi, rows = _span(mask, decode)
    for y in range(rows):
        if decode and st[3] != 0:
            return  # ran off the end of the data (or a sample out of range): stop early
        ew = 0
        x = lo[y]
        stop = hi[y] + 1
        while x < stop:
            if mask[y, x] == 0:
                p, _, _ = _predict(r, y, x, w, mid, pred, scale)
                r[y, x] = p
                residual_level[y, x] = 0
                ew = 0
                x += 1
                continue
            group = joint and x + 3 < w and mask[y, x + 1] and mask[y, x + 2] and mask[y, x + 3]
            if group and not decode:
                # Model the four first (the decoder sees the same values after decoding).
                ew0 = ew
                for k in range(4):
                    xk = x + k
                    p, xt, c, hs, flip, q, qz = _seed_model(
                        r, y, xk, w, mid, pred, scale, thresholds, ml, bias, bias_sum, bias_n,
                        mode, maxval, ew0, side[y, xk],
                    )  # fmt: skip
                    value = plane[y, xk]
                    gm[k] = _map(value - xt, xt, maxval, flip)
                    gd[k] = min(gm[k], JA - 1)
                    gq[k] = q
                    gqz[k] = qz
                    ew0 = _commit(
                        r, y, xk, value, p, xt, c, bias and not ml, bias_sum, bias_n, scale,
                        residual_level,
                    )  # fmt: skip
                    if ml:  # the ML context's sign is the flip
                        _ml_update(
                            hist, mode, total, hs, (p - value) if flip else (value - p), scale
                        )
                _code_joint(st, buf, model, False, gd, (gq[0] % N_ENERGY) * JQ // N_ENERGY)
                for k in range(4):
                    if gd[k] == JA - 1:
                        _code_symbol(st, buf, model, False, gm[k] - (JA - 1), gq[k], gqz[k], emax)
                ew = ew0
                x += 4
                continue
            count = 4 if group else 1
            for k in range(count):
                xk = x + k
                p, xt, c, hs, flip, q, qz = _seed_model(
                    r, y, xk, w, mid, pred, scale, thresholds, ml, bias, bias_sum, bias_n,
                    mode, maxval, ew, side[y, xk],
                )  # fmt: skip
                if group:  # decoding a group: the joint symbol first, then the escapes
                    if k == 0:
                        _code_joint(st, buf, model, True, gd, (q % N_ENERGY) * JQ // N_ENERGY)
                    m = gd[k]
                    if m == JA - 1:
                        m += _code_symbol(st, buf, model, True, 0, q, qz, emax)
                    value = _unmap(m, xt, maxval, flip)
                elif decode:
                    m = _code_symbol(st, buf, model, True, 0, q, qz, emax)
                    value = _unmap(m, xt, maxval, flip)
                else:
                    value = plane[y, xk]
                    m = _map(value - xt, xt, maxval, flip)
                    _code_symbol(st, buf, model, False, m, q, qz, emax)
                if value < 0 or value > maxval:  # only a corrupt stream gets here
                    value = min(max(value, 0), maxval)
                    st[3] += 1 << 20  # flag: the caller reports a corrupt stream
                ew = _commit(
                    r, y, xk, value, p, xt, c, bias and not ml, bias_sum, bias_n, scale,
                    residual_level,
                )  # fmt: skip
                if ml:
                    _ml_update(hist, mode, total, hs, (p - value) if flip else (value - p), scale)
            x += count
    if decode:
        for y in range(h):
            for x in range(w):
                plane[y, x] = r[y, x]
