"""Packet-level forward error correction: a systematic Reed-Solomon erasure code over GF(2^8).

A *block* is ``k`` consecutive media packets (sequence numbers ``base .. base+k-1``, one video
frame or a slice of a large one); the sender adds ``m`` parity packets, and any ``k`` of the
``k + m`` packets rebuild the block, so a burst of up to ``m`` losses inside a block is repaired
without a round trip. The generator is ``[I; C]`` with a Cauchy matrix ``C``, whose square
submatrices are all invertible (the MDS property).

Wire format of a parity packet (an RTP packet of the FEC SSRC and payload type), payload::

    0        1        2        3
    +--------+--------+--------+--------+
    |V=1|rsvd|   k    |   m    | index  |   k data packets, m parities, this one's row
    +--------+--------+--------+--------+
    |   base sequence |  (reserved 0)   |
    +--------+--------+--------+--------+
    |          media SSRC               |
    +--------+--------+--------+--------+
    |  parity symbol (max symbol length bytes) ...

A *symbol* is one media packet as the code sees it: ``[marker<<7 | payload type] (1 byte),
RTP timestamp (4), payload length (2), payload``, zero-padded to the block's longest symbol.
The sequence number of a rebuilt packet is its row, its SSRC the header's.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
from numpy.typing import NDArray

from shared.protocol.errors import MalformedPacket
from shared.protocol.rtp import RtpPacket

FEC_HEADER = struct.Struct("!BBBBHHI")
_SYMBOL_HEADER = struct.Struct("!BIH")
#: Most data packets one block may hold (k + m <= 255 keeps the Cauchy points distinct).
MAX_BLOCK = 128
MAX_PARITY = 64


def _gf_tables() -> tuple[NDArray[np.uint8], NDArray[np.uint8], NDArray[np.uint8]]:
    exp = np.zeros(512, dtype=np.int64)
    log = np.zeros(256, dtype=np.int64)
    x = 1
    for i in range(255):
        exp[i] = x
        log[x] = i
        x <<= 1
        if x & 0x100:
            x ^= 0x11D  # the usual primitive polynomial x^8 + x^4 + x^3 + x^2 + 1
    exp[255:510] = exp[:255]
    a = np.arange(256)
    mul = exp[(log[:, None] + log[None, :]) % 255].astype(np.uint8)
    mul[0, :] = 0
    mul[:, 0] = 0
    inv = np.zeros(256, dtype=np.uint8)
    inv[1:] = exp[(255 - log[a[1:]]) % 255]
    return mul, inv, exp.astype(np.uint8)


#: ``MUL[a, b]`` is the GF(2^8) product; ``INV[a]`` the inverse (``INV[0]`` unused).
MUL, INV, _EXP = _gf_tables()


@lru_cache(maxsize=256)
def cauchy(k: int, m: int) -> NDArray[np.uint8]:
    """The ``(m, k)`` Cauchy parity matrix ``C[i, j] = 1 / (x_i + y_j)``, ``x_i = k + i``."""
    rows = np.arange(k, k + m, dtype=np.int64)[:, None]
    cols = np.arange(k, dtype=np.int64)[None, :]
    out: NDArray[np.uint8] = INV[rows ^ cols]
    out.setflags(write=False)
    return out


#: :data:`MUL` flat: the product ``a * b`` at ``a << 8 | b``.
_MUL_FLAT = MUL.ravel()


def _combine(coeffs: NDArray[np.uint8], symbols: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """``coeffs @ symbols`` over GF(2^8): ``(r, n) x (n, L) -> (r, L)``.

    The products are one gather from the flat table at 16-bit indices ``a << 8 | b``
    (3-4x faster than indexing the 2-D table with two broadcast arrays: the sender does
    this for every frame's parity)."""
    if coeffs.shape[1] == 0:
        return np.zeros((coeffs.shape[0], symbols.shape[1]), dtype=np.uint8)
    index = (coeffs.astype(np.uint16)[:, :, None] << 8) | symbols[None, :, :]
    out: NDArray[np.uint8] = np.bitwise_xor.reduce(_MUL_FLAT.take(index), axis=1)
    return out


def _invert(matrix: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Gauss-Jordan inverse of a square matrix over GF(2^8)."""
    n = matrix.shape[0]
    work = np.concatenate([matrix.astype(np.uint8), np.eye(n, dtype=np.uint8)], axis=1)
    for col in range(n):
        pivot = next(r for r in range(col, n) if work[r, col])
        if pivot != col:
            work[[col, pivot]] = work[[pivot, col]]
        work[col] = MUL[INV[work[col, col]]][work[col]]
        for r in range(n):
            if r != col and work[r, col]:
                work[r] ^= MUL[work[r, col]][work[col]]
    return work[:, n:]


def symbol_of(packet: RtpPacket) -> bytes:
    """The code's view of a media packet (see the module docstring)."""
    head = (0x80 if packet.marker else 0) | packet.payload_type
    return _SYMBOL_HEADER.pack(head, packet.timestamp, len(packet.payload)) + packet.payload


def packet_of(symbol: bytes, sequence: int, ssrc: int) -> RtpPacket:
    """Rebuild a media packet from its symbol (trailing zero padding allowed)."""
    if len(symbol) < _SYMBOL_HEADER.size:
        raise MalformedPacket("fec-symbol", "FEC symbol shorter than its header")
    head, ts, size = _SYMBOL_HEADER.unpack_from(symbol)
    if _SYMBOL_HEADER.size + size > len(symbol):
        raise MalformedPacket("fec-symbol", f"FEC symbol claims {size} payload bytes")
    payload = symbol[_SYMBOL_HEADER.size : _SYMBOL_HEADER.size + size]
    return RtpPacket(head & 0x7F, sequence & 0xFFFF, ts, ssrc, payload, bool(head & 0x80))


def _matrix(symbols: list[bytes]) -> NDArray[np.uint8]:
    size = max(len(s) for s in symbols)
    out = np.zeros((len(symbols), size), dtype=np.uint8)
    for i, s in enumerate(symbols):
        out[i, : len(s)] = np.frombuffer(s, dtype=np.uint8)
    return out


def encode_parity(packets: list[RtpPacket], m: int) -> list[bytes]:
    """The ``m`` parity payloads (FEC header + symbol) protecting consecutive ``packets``."""
    k = len(packets)
    if not 1 <= k <= MAX_BLOCK or not 1 <= m <= MAX_PARITY:
        raise ValueError(f"FEC block of {k} + {m} packets is out of range")
    parity = _combine(cauchy(k, m), _matrix([symbol_of(p) for p in packets]))
    base, ssrc = packets[0].sequence, packets[0].ssrc
    return [FEC_HEADER.pack(0x40, k, m, i, base, 0, ssrc) + parity[i].tobytes() for i in range(m)]


@dataclass(slots=True)
class ParityPacket:
    """A parsed parity packet."""

    k: int
    m: int
    index: int
    base: int
    media_ssrc: int
    symbol: bytes


def parse_parity(payload: bytes) -> ParityPacket:
    """Parse a parity packet's payload.

    Raises
    ------
    MalformedPacket
        ``fec-short``, ``fec-version``, ``fec-block``.
    """
    if len(payload) < FEC_HEADER.size + _SYMBOL_HEADER.size:
        raise MalformedPacket("fec-short", f"FEC payload of {len(payload)} bytes")
    first, k, m, index, base, _, ssrc = FEC_HEADER.unpack_from(payload)
    if first >> 6 != 1:
        raise MalformedPacket("fec-version", f"FEC version {first >> 6}, expected 1")
    if not (1 <= k <= MAX_BLOCK and 1 <= m <= MAX_PARITY and index < m):
        raise MalformedPacket("fec-block", f"FEC block k={k} m={m} index={index} out of range")
    return ParityPacket(k, m, index, base, ssrc, payload[FEC_HEADER.size :])


def recover(
    k: int, m: int, data: dict[int, bytes], parity: dict[int, bytes]
) -> dict[int, bytes] | None:
    """Rebuild the missing data symbols of a block.

    Parameters
    ----------
    k, m : int
        Data and parity counts.
    data : dict of int to bytes
        Received data symbols by row (0..k-1).
    parity : dict of int to bytes
        Received parity symbols by parity index (0..m-1), all of one length.

    Returns
    -------
    dict of int to bytes or None
        The missing rows' symbols (zero-padded), or ``None`` when fewer than ``k`` packets
        of the block arrived.
    """
    missing = [r for r in range(k) if r not in data]
    if not missing:
        return {}
    if len(data) + len(parity) < k:
        return None
    use = sorted(parity)[: len(missing)]
    size = len(parity[use[0]])
    if any(len(parity[i]) != size for i in use):
        raise MalformedPacket("fec-symbol", "parity symbols of one block differ in length")
    # Rows of the generator for what we have: identity rows for data, Cauchy rows for parity.
    rows = sorted(data)
    gen = np.zeros((k, k), dtype=np.uint8)
    have = np.zeros((k, size), dtype=np.uint8)
    c = cauchy(k, m)
    for i, r in enumerate(rows):
        gen[i, r] = 1
        sym = data[r][:size]
        have[i, : len(sym)] = np.frombuffer(sym, dtype=np.uint8)
    for i, p in enumerate(use, start=len(rows)):
        gen[i] = c[p]
        have[i] = np.frombuffer(parity[p], dtype=np.uint8)
    # Only the missing rows of inverse(gen) are needed.
    inv = _invert(gen)
    out = _combine(inv[missing], have)
    return {r: out[i].tobytes() for i, r in enumerate(missing)}


def parity_count(k: int, loss: float, residual: float = 0.01, max_ratio: float = 0.5) -> int:
    """Parities for a ``k``-packet block so that, at independent loss ``loss``, the block
    fails (more than ``m`` of its ``k + m`` packets lost) with probability below
    ``residual``; at least 1, at most ``max_ratio * k`` (and :data:`MAX_PARITY`)."""
    p = min(max(loss, 0.0), 0.5)
    cap = max(1, min(MAX_PARITY, math.ceil(max_ratio * k)))
    for m in range(1, cap + 1):
        n = k + m
        ok = sum(math.comb(n, j) * p**j * (1 - p) ** (n - j) for j in range(m + 1))
        if 1.0 - ok < residual:
            return m
    return cap


@dataclass(slots=True)
class FecBlockState:
    """What a receiver knows of one block: its shape and the parities that arrived."""

    k: int
    m: int
    media_ssrc: int
    parity: dict[int, bytes] = field(default_factory=dict)
    done: bool = False
