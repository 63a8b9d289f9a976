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


def test_cauchy_generator_is_mds_for_small_blocks() -> None:
    # every square submatrix of a Cauchy matrix is invertible: spot-check many
    rng = np.random.default_rng(0)
    c = fec.cauchy(20, 6)
    for _ in range(200):
        n = int(rng.integers(1, 7))
        rows = rng.choice(6, n, replace=False)
        cols = rng.choice(20, n, replace=False)
        fec._invert(c[np.ix_(rows, cols)])  # raises StopIteration if singular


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
    out = []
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
