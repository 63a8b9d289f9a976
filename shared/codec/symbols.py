"""Binarisations shared by the lossy coder's syntax elements, over the binary range coder.

Each helper both encodes and decodes (``decode`` flag) and returns the value, so encoder
and decoder run one code path: ``v = code_ueg(st, buf, model, ctx, n_ctx, v, decode)``.
"""

from __future__ import annotations

import numba
import numpy as np
from numpy.typing import NDArray

from shared.codec.rangecoder import decode_bit, decode_bypass, encode_bit, encode_bypass

#: Largest magnitude the Exp-Golomb escapes carry (a corrupt stream cannot loop longer).
MAX_EXP = 24


@numba.njit(cache=True, inline="always")
def bit(  # pragma: no cover - compiled
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    ctx: int,
    b: int,
    decode: bool,
) -> int:
    """One adaptive binary decision under context ``ctx``."""
    if decode:
        return decode_bit(st, buf, model, ctx)
    encode_bit(st, buf, model, ctx, b)
    return b


@numba.njit(cache=True, inline="always")
def bypass(  # pragma: no cover - compiled
    st: NDArray[np.int64], buf: NDArray[np.uint8], b: int, decode: bool
) -> int:
    """One equiprobable bit."""
    if decode:
        return decode_bypass(st, buf)
    encode_bypass(st, buf, b)
    return b


@numba.njit(cache=True)
def eg0(  # pragma: no cover - compiled
    st: NDArray[np.int64], buf: NDArray[np.uint8], v: int, decode: bool
) -> int:
    """Exp-Golomb order 0 of ``v >= 0`` in bypass bits (escapes of the unary codes)."""
    if decode:
        k = 0
        while decode_bypass(st, buf) == 1:
            k += 1
            if k > MAX_EXP:
                st[3] += 1 << 20  # corrupt: the caller sees the overrun
                return 0
        v = 0
        for i in range(k - 1, -1, -1):
            v |= decode_bypass(st, buf) << i
        return v + (1 << k) - 1
    w = v + 1
    k = 0
    while (w >> (k + 1)) != 0:
        k += 1
    for _ in range(k):
        encode_bypass(st, buf, 1)
    encode_bypass(st, buf, 0)
    for i in range(k - 1, -1, -1):
        encode_bypass(st, buf, (w >> i) & 1)
    return v


@numba.njit(cache=True)
def ueg(  # pragma: no cover - compiled
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    ctx: int,
    n_ctx: int,
    cutoff: int,
    v: int,
    decode: bool,
) -> int:
    """``v >= 0``: unary up to ``cutoff`` (bin i under ``ctx + min(i, n_ctx - 1)``), then EG0."""
    n = 0
    while n < cutoff:
        more = bit(st, buf, model, ctx + min(n, n_ctx - 1), 1 if v > n else 0, decode)
        if not more:
            return n
        n += 1
    return cutoff + eg0(st, buf, v - cutoff, decode)


@numba.njit(cache=True)
def signed(  # pragma: no cover - compiled
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    ctx: int,
    n_ctx: int,
    cutoff: int,
    v: int,
    decode: bool,
) -> int:
    """A signed value: zero flag (``ctx``), magnitude - 1 by :func:`ueg` (``ctx + 1 ...``), sign."""
    nz = bit(st, buf, model, ctx, 1 if v != 0 else 0, decode)
    if not nz:
        return 0
    m = ueg(st, buf, model, ctx + 1, n_ctx, cutoff, abs(v) - 1, decode) + 1
    s = bypass(st, buf, 1 if v < 0 else 0, decode)
    return -m if s else m
