"""An adaptive binary range coder (LZMA's carry-less-cache design), compiled with numba.

Probabilities are 12-bit estimates of P(bit = 0), one per context, adapted after every bit
with a rate that starts fast and slows down as the context sees more bits (shift 1, 2, 3,
... up to :data:`MAX_SHIFT`: a cheap approximation of counting). All arithmetic is integer,
so encoder and decoder agree bit for bit on every machine.

State layout (int64 arrays, so the numba kernels can share them):

- encoder ``st``: ``[low, range, cache, cache_size, out_pos]``; output into a preallocated
  ``uint8`` buffer;
- decoder ``st``: ``[code, range, in_pos, overrun]``; ``overrun`` counts bytes read past
  the end of the input (a truncated stream), which the caller turns into an error.

A model is one int32 array, a context per element: the probability in the low 16 bits and
the number of bits seen (capped at 255) above them. (Keeping the count in a separate uint8
array made every coded bit ~15x slower: the narrow stores defeat the CPU's store-to-load
forwarding on the coder state.)

A decoder can tell from a stream's length alone that it is too short for what its header
claims (:func:`min_bytes_read`): every adaptive decision narrows the range by at least a
fixed factor once its context has adapted, and the decoder reads a byte each time the
range shrinks by 256, so a stream shorter than that floor would run off its end. The
decoders check it before they allocate for the picture a header claims.
"""

from __future__ import annotations

import functools
import math

import numba
import numpy as np
from numpy.typing import NDArray

PROB_BITS = 12
PROB_ONE = 1 << PROB_BITS
MAX_SHIFT = 6
_TOP = 1 << 24
# Adaptation shift after n observations: 1, 2, 2, 3, 3, 3, 3, 4 ... capped at MAX_SHIFT.
SHIFTS = np.minimum(np.floor(np.log2(np.arange(256) + 2)).astype(np.int32), MAX_SHIFT).astype(
    np.int32
)
COUNT_LIMIT = 255
_RANGE_BITS = 32


def _adapt(p: NDArray[np.int64], shift: int) -> NDArray[np.int64]:
    """Every probability one decision (a 0 or a 1) can move the probabilities ``p`` to."""
    zero = p + ((PROB_ONE - p) >> shift)
    one = p - (p >> shift)
    return np.asarray(np.clip(np.concatenate([zero, one]), 1, PROB_ONE - 1), np.int64)


@functools.cache
def min_decision_bits() -> float:
    """The least information one decision carries once its context has seen
    :data:`COUNT_LIMIT` bits, whatever the bits were.

    Returns
    -------
    float
        A lower bound, in bits, on ``-log2`` of the factor by which such a decision narrows
        the decoder's range (about 0.0092: the adapted probabilities stay within 26..4070
        of 4096).

    Notes
    -----
    The probabilities a context can hold are enumerated exactly: from 1/2 through the
    adaptation shifts of its first :data:`COUNT_LIMIT` bits (both outcomes each time), then
    closed under the final shift. A 0 leaves ``(range >> 12) * p <= range * p / 4096``; a
    1 leaves ``range - (range >> 12) * p <= range * (1 - p / 4096) + p``, and the range is
    at least 2**24 before every decision.
    """
    p = np.array([PROB_ONE // 2], np.int64)
    for count in range(COUNT_LIMIT):
        p = np.unique(_adapt(p, int(SHIFTS[count])))
    shift = int(SHIFTS[COUNT_LIMIT])
    while True:
        grown = np.unique(np.concatenate([p, _adapt(p, shift)]))
        if grown.size == p.size:
            break
        p = grown
    floor_range = float(_TOP)
    narrowest = max(
        float(p.max()) / PROB_ONE,
        float(((PROB_ONE - p) / PROB_ONE + p / floor_range).max()),
    )
    return -math.log2(narrowest)


def min_bytes_read(decisions: int, contexts: int) -> int:
    """A floor on the bytes a decoder reads to decode ``decisions`` adaptive decisions with a
    fresh model of ``contexts`` contexts (:func:`new_model`).

    Parameters
    ----------
    decisions : int
        Decisions the stream must hold at least (e.g. one per coded pixel).
    contexts : int
        Size of the model: the first :data:`COUNT_LIMIT` decisions of each context are
        counted as free (they may be cheaper than :func:`min_decision_bits`).

    Returns
    -------
    int
        The decoder reads at least this many bytes (its initial 5, then one per 8 bits of
        narrowing beyond the first 8), so a shorter stream cannot decode without running
        off its end: a decoder may refuse it before decoding anything.
    """
    adapted = max(0, decisions - contexts * COUNT_LIMIT)
    bits = adapted * min_decision_bits() * (1 - 1e-9)  # float rounding never tightens it
    return 5 + max(0, math.floor((bits - (_RANGE_BITS - 24)) / 8))


def new_model(size: int) -> NDArray[np.int32]:
    """A fresh model of ``size`` binary contexts (p = 1/2, nothing seen)."""
    return np.full(size, PROB_ONE // 2, np.int32)


def new_encoder() -> NDArray[np.int64]:
    return np.array([0, 0xFFFFFFFF, 0, 1, 0], np.int64)


@numba.njit(cache=True)
def _shift_low(st: NDArray[np.int64], out: NDArray[np.uint8]) -> None:  # pragma: no cover
    low = st[0]
    if low < 0xFF000000 or low >= (1 << 32):
        carry = low >> 32
        temp = st[2]
        while True:
            if st[4] < out.shape[0]:  # the caller sees out_pos > len(out) and retries
                out[st[4]] = (temp + carry) & 0xFF
            st[4] += 1
            temp = 0xFF
            st[3] -= 1
            if st[3] == 0:
                break
        st[2] = (low >> 24) & 0xFF
    st[3] += 1
    st[0] = (low & 0x00FFFFFF) << 8


@numba.njit(cache=True, inline="always")
def encode_bit(  # pragma: no cover - compiled
    st: NDArray[np.int64], out: NDArray[np.uint8], model: NDArray[np.int32], i: int, bit: int
) -> None:
    state = model[i]
    p = state & 0xFFFF
    c = state >> 16
    shift = SHIFTS[c]
    bound = (st[1] >> PROB_BITS) * p
    if bit == 0:
        st[1] = bound
        p += (PROB_ONE - p) >> shift
    else:
        st[0] += bound
        st[1] -= bound
        p -= p >> shift
    p = min(max(p, 1), PROB_ONE - 1)
    if c < COUNT_LIMIT:
        c += 1
    model[i] = p | (c << 16)
    while st[1] < _TOP:
        st[1] <<= 8
        # _shift_low, written out: numba's inlining of it here costs ~10x per bit.
        low = st[0]
        if low < 0xFF000000 or low >= (1 << 32):
            carry = low >> 32
            temp = st[2]
            while True:
                if st[4] < out.shape[0]:
                    out[st[4]] = (temp + carry) & 0xFF
                st[4] += 1
                temp = 0xFF
                st[3] -= 1
                if st[3] == 0:
                    break
            st[2] = (low >> 24) & 0xFF
        st[3] += 1
        st[0] = (low & 0x00FFFFFF) << 8


@numba.njit(cache=True)
def finish(st: NDArray[np.int64], out: NDArray[np.uint8]) -> int:  # pragma: no cover
    """Flush the encoder; returns the number of bytes written."""
    for _ in range(5):
        _shift_low(st, out)
    return int(st[4])


@numba.njit(cache=True, inline="always")
def _next_byte(st: NDArray[np.int64], data: NDArray[np.uint8]) -> int:  # pragma: no cover
    pos = st[2]
    st[2] = pos + 1
    if pos < data.shape[0]:
        return int(data[pos])
    st[3] += 1
    return 0


@numba.njit(cache=True)
def new_decoder(data: NDArray[np.uint8]) -> NDArray[np.int64]:  # pragma: no cover
    st = np.zeros(4, np.int64)
    st[1] = 0xFFFFFFFF
    for _ in range(5):
        st[0] = ((st[0] << 8) | _next_byte(st, data)) & 0xFFFFFFFFFF
    st[0] &= 0xFFFFFFFF
    return st


@numba.njit(cache=True, inline="always")
def decode_bit(  # pragma: no cover - compiled
    st: NDArray[np.int64], data: NDArray[np.uint8], model: NDArray[np.int32], i: int
) -> int:
    state = model[i]
    p = state & 0xFFFF
    c = state >> 16
    shift = SHIFTS[c]
    bound = (st[1] >> PROB_BITS) * p
    if st[0] < bound:
        st[1] = bound
        bit = 0
        p += (PROB_ONE - p) >> shift
    else:
        st[0] -= bound
        st[1] -= bound
        bit = 1
        p -= p >> shift
    p = min(max(p, 1), PROB_ONE - 1)
    if c < COUNT_LIMIT:
        c += 1
    model[i] = p | (c << 16)
    while st[1] < _TOP:
        st[1] <<= 8
        pos = st[2]
        st[2] = pos + 1
        byte = 0
        if pos < data.shape[0]:
            byte = data[pos]
        else:
            st[3] += 1
        st[0] = ((st[0] << 8) | byte) & 0xFFFFFFFF
    return bit


@numba.njit(cache=True, inline="always")
def encode_bypass(  # pragma: no cover - compiled
    st: NDArray[np.int64], out: NDArray[np.uint8], bit: int
) -> None:
    """One equiprobable bit (signs, Exp-Golomb suffixes): no model, half the range."""
    half = st[1] >> 1
    if bit:
        st[0] += half
        st[1] -= half
    else:
        st[1] = half
    while st[1] < _TOP:
        st[1] <<= 8
        low = st[0]
        if low < 0xFF000000 or low >= (1 << 32):
            carry = low >> 32
            temp = st[2]
            while True:
                if st[4] < out.shape[0]:
                    out[st[4]] = (temp + carry) & 0xFF
                st[4] += 1
                temp = 0xFF
                st[3] -= 1
                if st[3] == 0:
                    break
            st[2] = (low >> 24) & 0xFF
        st[3] += 1
        st[0] = (low & 0x00FFFFFF) << 8


@numba.njit(cache=True, inline="always")
def decode_bypass(  # pragma: no cover - compiled
    st: NDArray[np.int64], data: NDArray[np.uint8]
) -> int:
    """Inverse of :func:`encode_bypass`."""
    half = st[1] >> 1
    if st[0] < half:
        st[1] = half
        bit = 0
    else:
        st[0] -= half
        st[1] -= half
        bit = 1
    while st[1] < _TOP:
        st[1] <<= 8
        pos = st[2]
        st[2] = pos + 1
        byte = 0
        if pos < data.shape[0]:
            byte = data[pos]
        else:
            st[3] += 1
        st[0] = ((st[0] << 8) | byte) & 0xFFFFFFFF
    return bit


# --- The same coder with its state in scalars (the plane kernels' inner loops): each call
# takes the state and returns it, so the compiler keeps it in registers through a pixel loop.
# In ``st`` (above) every coded bit loads and stores the state through memory, which the
# compiler cannot keep in registers across the model's stores (numba gives it no alias
# information): measured on 512x512 gray images, the plane encoder's kernel ~30 % faster.
# Bit for bit the same arithmetic as :func:`encode_bit` / :func:`decode_bit` (the clamp of
# ``p`` to 1 .. PROB_ONE - 1 is left out: from 1/2, both updates keep it inside).


@numba.njit(cache=True, inline="always")
def encode_bit_s(  # noqa: PLR0913  # pragma: no cover - compiled
    low: int,
    rng: int,
    cache: int,
    csize: int,
    pos: int,
    out: NDArray[np.uint8],
    model: NDArray[np.int32],
    i: int,
    bit: int,
) -> tuple[int, int, int, int, int]:
    """:func:`encode_bit` on the state ``(low, range, cache, cache_size, out_pos)``;
    returns the new state."""
    state = model[i]
    p = state & 0xFFFF
    c = state >> 16
    shift = SHIFTS[c]
    bound = (rng >> PROB_BITS) * p
    if bit == 0:
        rng = bound
        p += (PROB_ONE - p) >> shift
    else:
        low += bound
        rng -= bound
        p -= p >> shift
    if c < COUNT_LIMIT:
        c += 1
    model[i] = p | (c << 16)
    while rng < _TOP:
        rng <<= 8
        if low < 0xFF000000 or low >= (1 << 32):
            carry = low >> 32
            temp = cache
            while True:
                if pos < out.shape[0]:  # the caller sees out_pos > len(out) and retries
                    out[pos] = (temp + carry) & 0xFF
                pos += 1
                temp = 0xFF
                csize -= 1
                if csize == 0:
                    break
            cache = (low >> 24) & 0xFF
        csize += 1
        low = (low & 0x00FFFFFF) << 8
    return low, rng, cache, csize, pos


@numba.njit(cache=True, inline="always")
def decode_bit_s(  # pragma: no cover - compiled
    code: int,
    rng: int,
    pos: int,
    overrun: int,
    data: NDArray[np.uint8],
    model: NDArray[np.int32],
    i: int,
) -> tuple[int, int, int, int, int]:
    """:func:`decode_bit` on the state ``(code, range, in_pos, overrun)``; returns
    ``(bit, code, range, in_pos, overrun)``."""
    state = model[i]
    p = state & 0xFFFF
    c = state >> 16
    shift = SHIFTS[c]
    bound = (rng >> PROB_BITS) * p
    if code < bound:
        rng = bound
        bit = 0
        p += (PROB_ONE - p) >> shift
    else:
        code -= bound
        rng -= bound
        bit = 1
        p -= p >> shift
    if c < COUNT_LIMIT:
        c += 1
    model[i] = p | (c << 16)
    while rng < _TOP:
        rng <<= 8
        byte = 0
        if pos < data.shape[0]:
            byte = data[pos]
        else:
            overrun += 1
        pos += 1
        code = ((code << 8) | byte) & 0xFFFFFFFF
    return bit, code, rng, pos, overrun
