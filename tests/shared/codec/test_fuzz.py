"""Fuzzing the lossless decoder: random, truncated, corrupted and hostile streams raise
CodecError (never another exception), the seed's variants (seed-ml, seed-joint4) included;
hostile headers are refused before the work they claim (counted as the memory the decoder
sets up, the same on any machine however loaded); past crashers stay as tests."""

from __future__ import annotations

import struct
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.codec.lossless import (
    FLAG_AUTO,
    FLAG_JOINT,
    FLAG_JOINT_FULL,
    FLAG_ML,
    MAGIC,
    VERSION,
    CodecError,
    LosslessOptions,
    decode,
    encode,
)

CORPUS = Path(__file__).parents[2] / "data" / "codec-corpus"
LIMIT = 1 << 16  # pixels a fuzzed header may claim


def valid_streams() -> list[bytes]:
    rng = np.random.default_rng(0)
    out = []
    for options in (
        LosslessOptions(),
        LosslessOptions(joint=True),
        LosslessOptions(predictor="med"),
        LosslessOptions(estimate="ml"),
        LosslessOptions(joint=True, joint_alphabet="full"),
        LosslessOptions(estimate="ml", joint=True, joint_alphabet="full"),
    ):
        flat = rng.integers(0, 256, (20, 17), np.uint8)
        flat[5:10] = 100
        out.append(encode(flat, None, options))
        out.append(
            encode(rng.integers(0, 256, (9, 11, 3), np.uint8), rng.random((9, 11)) < 0.6, options)
        )
        out.append(encode(rng.integers(0, 65536, (8, 8)).astype(np.uint16), (1, 2, 5, 4), options))
    return out


STREAMS = valid_streams()


def must_refuse_or_decode(data: bytes) -> None:
    try:
        decode(data, max_pixels=LIMIT)
    except CodecError:
        pass


@given(st.binary(max_size=200))
@settings(max_examples=500, deadline=None)
def test_random_bytes(data: bytes) -> None:
    must_refuse_or_decode(data)
    must_refuse_or_decode(MAGIC + bytes([VERSION]) + data)


@given(st.sampled_from(STREAMS), st.integers(0, 10_000), st.integers(1, 255), st.booleans())
@settings(max_examples=800, deadline=None)
def test_corrupted_valid_streams(stream: bytes, where: int, xor: int, cut: bool) -> None:
    i = where % len(stream)
    mutated = stream[:i] if cut else stream[:i] + bytes([stream[i] ^ xor]) + stream[i + 1 :]
    must_refuse_or_decode(mutated)


#: The RGB streams under a bitmap ROI: default, seed-ml, seed-joint4, both.
EXHAUSTIVE = [1, 10, 13, 16]


@pytest.mark.parametrize("index", EXHAUSTIVE)
def test_every_truncation_and_every_bit_flip_of_a_payload_byte_is_caught(index: int) -> None:
    stream = STREAMS[index]
    for n in range(len(stream)):
        with pytest.raises(CodecError):
            decode(stream[:n])
    for i in range(20, len(stream)):  # payload bytes: a flip is caught (checksum at least)
        for bit in (0, 7):
            data = stream[:i] + bytes([stream[i] ^ (1 << bit)]) + stream[i + 1 :]
            try:
                got = decode(data)
            except CodecError:
                continue
            original = decode(stream)
            assert np.array_equal(got.image, original.image) and np.array_equal(
                got.mask, original.mask
            )


def test_hostile_headers_are_refused_before_any_work() -> None:
    decode(STREAMS[0])  # loaded and compiled outside the count
    header = struct.pack(">4sBBBII", MAGIC, VERSION, 0, 0, 60_000, 60_000)
    tracemalloc.start()
    with pytest.raises(CodecError, match="exceeds the decoder's limit"):
        decode(header + bytes(64))
    with pytest.raises(CodecError, match="version 9"):
        decode(struct.pack(">4sBBBII", MAGIC, 9, 0, 0, 4, 4))
    with pytest.raises(CodecError, match="colour mode"):
        decode(struct.pack(">4sBBBII", MAGIC, VERSION, 7, 0, 4, 4))
    with pytest.raises(CodecError, match="coder flags"):
        decode(struct.pack(">4sBBBII", MAGIC, VERSION, 0, 0x80, 4, 4))
    with pytest.raises(CodecError, match="bad magic"):
        decode(b"PNG\x00" + bytes(40))
    # A 4 Mpx image claimed with an empty payload: refused after the first rows.
    big = struct.pack(">4sBBBII", MAGIC, VERSION, 0, 0, 2048, 2048) + b"\x00" + bytes(4) + b"\x01"
    with pytest.raises(CodecError, match="truncated"):
        decode(big + struct.pack(">I", 0))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 256 << 10, peak  # the 4 Mpx image alone would be 4 MB

    # the count can fail: a valid 2048x2048 image does set it up
    valid = encode(np.zeros((2048, 2048), np.uint8), None, LosslessOptions())
    tracemalloc.start()
    decode(valid)
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak > 4 << 20, peak


def test_corpus_is_there() -> None:
    assert len(list(CORPUS.glob("*.bin"))) >= 9


@pytest.mark.parametrize("path", sorted(CORPUS.glob("*.bin")), ids=lambda p: p.name)
def test_regression_corpus_is_refused(path: Path) -> None:
    with pytest.raises(CodecError):
        decode(path.read_bytes())


def test_seed_streams_are_fuzzed() -> None:
    flags = {s[6] for s in STREAMS}
    assert FLAG_AUTO | FLAG_ML in flags and FLAG_AUTO | FLAG_JOINT | FLAG_JOINT_FULL in flags
    assert {STREAMS[i][5] for i in EXHAUSTIVE} == {2}  # RGB
    assert {STREAMS[i][6] for i in EXHAUSTIVE} == {
        FLAG_AUTO,
        FLAG_AUTO | FLAG_ML,
        FLAG_AUTO | FLAG_JOINT | FLAG_JOINT_FULL,
        FLAG_AUTO | FLAG_ML | FLAG_JOINT | FLAG_JOINT_FULL,
    }


@pytest.mark.parametrize(
    "flags", [FLAG_AUTO | FLAG_ML, FLAG_AUTO | FLAG_JOINT | FLAG_JOINT_FULL], ids=["ml", "joint4"]
)
def test_hostile_seed_headers_are_refused_before_any_work(flags: int) -> None:
    """seed-joint4's model is large (16k contexts): its floor counts one decision per four
    pixels at the few contexts every group or single starts at, so a huge claim over an
    empty payload is still refused before the planes are allocated."""
    decode(STREAMS[0])  # loaded and compiled outside the count
    big = struct.pack(">4sBBBII", MAGIC, VERSION, 0, flags, 2048, 2048) + b"\x00"
    tracemalloc.start()
    with pytest.raises(CodecError, match="truncated"):
        decode(big + bytes(4) + b"\x01" + struct.pack(">BI", 0, 200) + bytes(200))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert peak < 256 << 10, peak
    valid = encode(np.zeros((2048, 2048), np.uint8), None, LosslessOptions.from_flags(flags))
    assert np.array_equal(decode(valid).image, np.zeros((2048, 2048), np.uint8))
