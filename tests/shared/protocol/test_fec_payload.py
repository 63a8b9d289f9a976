"""Reed-Solomon erasure FEC (any k of k+m rebuild the block) and the payload formats."""

from __future__ import annotations

import random

import av
import numpy as np
import pytest
from aiortc.codecs.h264 import H264PayloadDescriptor
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.protocol import fec
from shared.protocol.errors import MalformedPacket
from shared.protocol.payload import (
    H264Depacketizer,
    fragment_au,
    packetize_h264,
    parse_fragment,
    split_annexb,
)
from shared.protocol.rtp import RtpPacket


def _block(k: int, rng: random.Random) -> list[RtpPacket]:
    return [
        RtpPacket(
            96,
            (65530 + i) & 0xFFFF,
            90_000,
            0xABCD,
            rng.randbytes(rng.randrange(0, 300)),
            i == k - 1,
        )
        for i in range(k)
    ]


@settings(max_examples=60, deadline=None)
@given(st.integers(1, 40), st.integers(1, 8), st.integers(0, 2**32), st.data())
def test_any_k_of_k_plus_m_rebuild_the_block(
    k: int, m: int, seed: int, data: st.DataObject
) -> None:
    rng = random.Random(seed)
    packets = _block(k, rng)
    parity = [fec.parse_parity(p) for p in fec.encode_parity(packets, m)]
    lost = data.draw(st.sets(st.integers(0, k + m - 1), max_size=m))
    have = {i: fec.symbol_of(p) for i, p in enumerate(packets) if i not in lost}
    par = {p.index: p.symbol for p in parity if k + p.index not in lost}
    rebuilt = fec.recover(k, m, have, par)
    assert rebuilt is not None
    for row, symbol in rebuilt.items():
        assert fec.packet_of(symbol, packets[0].sequence + row, 0xABCD) == packets[row]
    assert set(rebuilt) == {i for i in lost if i < k}


def test_too_many_losses_is_not_a_guess() -> None:
    packets = _block(10, random.Random(1))
    parity = {p.index: p.symbol for p in map(fec.parse_parity, fec.encode_parity(packets, 2))}
    have = {i: fec.symbol_of(p) for i, p in enumerate(packets) if i not in (0, 1, 2)}
    assert fec.recover(10, 2, have, parity) is None


def _gf_mul(a: int, b: int) -> int:
    """GF(2^8) product, shift and add (reduced by x^8 + x^4 + x^3 + x^2 + 1): a reference
    apart from the module's log/exp tables."""
    r = 0
    while b:
        if b & 1:
            r ^= a
        a <<= 1
        if a & 0x100:
            a ^= 0x11D
        b >>= 1
    return r


def _gf_matmul(a: np.ndarray, b: np.ndarray) -> list[list[int]]:
    n, inner, cols = a.shape[0], a.shape[1], b.shape[1]
    out = [[0] * cols for _ in range(n)]
    for i in range(n):
        for j in range(cols):
            for t in range(inner):
                out[i][j] ^= _gf_mul(int(a[i, t]), int(b[t, j]))
    return out


def test_field_tables_match_a_reference() -> None:
    for a in range(256):
        assert [int(v) for v in fec.MUL[a]] == [_gf_mul(a, b) for b in range(256)], a
        if a:
            assert _gf_mul(a, int(fec.INV[a])) == 1, a
    c = fec.cauchy(20, 6)  # C[i, j] (x_i + y_j) = 1, x_i = k + i, y_j = j
    assert all(_gf_mul(int(c[i, j]), (20 + i) ^ j) == 1 for i in range(6) for j in range(20))


def test_cauchy_generator_is_mds_for_small_blocks() -> None:
    # every square submatrix of a Cauchy matrix is invertible: spot-check many, each
    # inverse checked (A A^-1 = A^-1 A = I over GF(2^8), the product computed apart)
    rng = np.random.default_rng(0)
    c = fec.cauchy(20, 6)
    for _ in range(200):
        n = int(rng.integers(1, 7))
        rows = rng.choice(6, n, replace=False)
        cols = rng.choice(20, n, replace=False)
        a = c[np.ix_(rows, cols)]
        inv = fec._invert(a)  # raises StopIteration if singular
        eye = np.eye(n, dtype=int).tolist()
        assert _gf_matmul(a, inv) == eye and _gf_matmul(inv, a) == eye, (rows, cols)
    # zeros on the diagonal (the pivot search swaps rows), and a singular matrix refused
    a = np.array([[0, 7, 1], [3, 0, 9], [5, 2, 0]], np.uint8)
    assert _gf_matmul(a, fec._invert(a)) == np.eye(3, dtype=int).tolist()
    with pytest.raises(StopIteration):
        fec._invert(np.array([[2, 4], [2, 4]], np.uint8))


def test_parity_count_grows_with_loss() -> None:
    counts = [fec.parity_count(20, p, 0.1) for p in (0.0, 0.01, 0.05, 0.1, 0.2)]
    assert counts == sorted(counts) and counts[0] == 1 and counts[-1] <= 10


@given(st.binary(max_size=20_000), st.integers(0, 65535), st.booleans(), st.integers(20, 1400))
def test_access_unit_fragments_round_trip(au: bytes, frame: int, key: bool, size: int) -> None:
    payloads = fragment_au(au, frame, key, size)
    assert all(len(p) <= size for p in payloads)
    parts = [parse_fragment(p) for p in payloads]
    assert [p.index for p in parts] == list(range(len(parts)))
    assert {(p.frame, p.key, p.count) for p in parts} == {(frame, key, len(parts))}
    assert b"".join(p.data for p in parts) == au


def test_access_unit_too_large_is_refused() -> None:
    with pytest.raises(ValueError, match="fragments"):
        fragment_au(bytes(5000 * 10), 0, False, 16)


def _x264_access_units(n: int = 12) -> list[bytes]:
    codec = av.CodecContext.create("libx264", "w")
    codec.width, codec.height, codec.pix_fmt = 320, 240, "yuv420p"
    codec.options = {"preset": "ultrafast", "tune": "zerolatency", "g": "6"}
    rng = np.random.default_rng(3)
    out: list[bytes] = []
    for i in range(n):
        img = rng.integers(0, 255, (240, 320, 3), np.uint8)
        frame = av.VideoFrame.from_ndarray(img, format="rgb24").reformat(format="yuv420p")
        frame.pts = i
        out.extend(bytes(p) for p in codec.encode(frame))
    out.extend(bytes(p) for p in codec.encode(None))
    return out


def test_h264_packetization_round_trip_and_aiortc_depacketizes() -> None:
    for au in _x264_access_units():
        nals = split_annexb(au)
        payloads = packetize_h264(nals, 1100)
        assert all(len(p) <= 1100 for p in payloads)
        ours = H264Depacketizer()
        theirs = b""
        for p in payloads:
            ours.push(p)
            theirs += H264PayloadDescriptor.parse(p)[1]
        rebuilt = ours.access_unit()
        assert split_annexb(rebuilt) == nals
        assert split_annexb(theirs) == nals


def test_h264_broken_fragment_is_refused() -> None:
    payloads = packetize_h264([b"\x65" + bytes(3000)], 1000)
    d = H264Depacketizer()
    d.push(payloads[0])
    with pytest.raises(MalformedPacket, match="inside an FU-A"):
        d.access_unit()
