"""Temporal lossless coding of a video ROI (issue 17): bit-exact round trips, starting at
any key unit, recovery after a lost unit, ROI changes mid-stream, fuzzing (only
CodecError)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shared.codec.lossless import CodecError
from shared.codec.temporal import (
    KIND_DELTA,
    KIND_KEY,
    TemporalDecoder,
    TemporalEncoder,
    decode_sequence,
    encode_sequence,
)

H, W = 48, 64


def ellipse(h: int = H, w: int = W, cx: float = 0.5, cy: float = 0.5) -> np.ndarray:
    yy, xx = np.mgrid[:h, :w]
    return np.asarray(((xx - cx * w) / (0.3 * w)) ** 2 + ((yy - cy * h) / (0.35 * h)) ** 2 <= 1)


def clip(n: int = 6, seed: int = 0) -> list[np.ndarray]:
    """A textured picture drifting by a pixel or two per frame, with sensor noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[: H + 40, : W + 40]
    base = 128 + 60 * np.sin(xx / 5.0) * np.cos(yy / 7.0) + rng.normal(0, 8, yy.shape)
    out = []
    for t in range(n):
        dy, dx = t, 2 * t
        f = base[dy : dy + H, dx : dx + W] + rng.normal(0, 2, (H, W))
        out.append(np.clip(np.rint(f), 0, 255).astype(np.uint8))
    return out


def kinds(units: list[bytes]) -> list[int]:
    return [u[5] for u in units]


def assert_exact(frame: np.ndarray, mask: np.ndarray, got: np.ndarray) -> None:
    assert got.dtype == np.uint8 and got.shape == frame.shape
    assert np.array_equal(got[mask], frame[mask])
    assert not got[~mask].any()


FRAMES = clip()
MASK = ellipse()
UNITS = encode_sequence(FRAMES, MASK, key_interval=3)


def test_round_trip_bit_exact() -> None:
    assert kinds(UNITS) == [KIND_KEY, KIND_DELTA, KIND_DELTA, KIND_KEY, KIND_DELTA, KIND_DELTA]
    for frame, got in zip(FRAMES, decode_sequence(UNITS), strict=True):
        assert_exact(frame, MASK, got)


def test_temporal_units_are_smaller_than_intra() -> None:
    intra = encode_sequence(FRAMES, MASK, key_interval=1)
    assert set(kinds(intra)) == {KIND_KEY}
    assert sum(map(len, UNITS[1:3])) < 0.9 * sum(map(len, intra[1:3]))


def test_random_frames_round_trip() -> None:
    rng = np.random.default_rng(1)
    frames = [rng.integers(0, 256, (H, W), np.uint8) for _ in range(4)]
    frames[2][:] = 0
    frames[3][:] = 255
    mask = rng.random((H, W)) < 0.5
    units = encode_sequence(frames, mask, key_interval=10)
    for frame, got in zip(frames, decode_sequence(units), strict=True):
        assert_exact(frame, mask, got)


def test_decoding_starts_at_any_key_unit() -> None:
    dec = TemporalDecoder()
    got = [dec.decode(u).image for u in UNITS[3:]]
    for frame, g in zip(FRAMES[3:], got, strict=True):
        assert_exact(frame, MASK, g)
    fresh = TemporalDecoder()
    with pytest.raises(CodecError, match="start at a key unit"):
        fresh.decode(UNITS[1])
    assert not fresh.synced


def test_lost_unit_recovered_at_next_key() -> None:
    dec = TemporalDecoder()
    dec.decode(UNITS[0])
    # unit 1 is lost: unit 2 depends on it and is refused, unit 3 (a key) resumes exactly
    with pytest.raises(CodecError, match="depends on unit 1"):
        dec.decode(UNITS[2])
    for i in (3, 4, 5):
        assert_exact(FRAMES[i], MASK, dec.decode(UNITS[i]).image)


def test_corrupt_unit_refuses_its_dependants() -> None:
    dec = TemporalDecoder()
    dec.decode(UNITS[0])
    bad = bytearray(UNITS[1])
    bad[len(bad) // 2] ^= 0x40
    with pytest.raises(CodecError):
        dec.decode(bytes(bad))
    with pytest.raises(CodecError, match="depends on unit 1"):
        dec.decode(UNITS[2])
    assert_exact(FRAMES[3], MASK, dec.decode(UNITS[3]).image)


def test_unit_of_another_stream_is_refused() -> None:
    other = encode_sequence(clip(seed=5), MASK, key_interval=3)
    dec = TemporalDecoder()
    dec.decode(UNITS[0])
    with pytest.raises(CodecError, match="depends on unit 0"):
        dec.decode(other[1])  # same index, another reference (its checksum differs)


def test_roi_change_forces_a_key_unit() -> None:
    masks = [MASK] * 3 + [ellipse(cx=0.4, cy=0.6)] * 3
    units = encode_sequence(FRAMES, masks, key_interval=100)
    assert kinds(units) == [KIND_KEY, KIND_DELTA, KIND_DELTA, KIND_KEY, KIND_DELTA, KIND_DELTA]
    dec = TemporalDecoder()
    for frame, mask, unit in zip(FRAMES, masks, units, strict=True):
        out = dec.decode(unit)
        assert np.array_equal(out.mask, mask)
        assert_exact(frame, mask, out.image)


def test_scene_cut_codes_a_key_unit() -> None:
    yy, xx = np.mgrid[:H, :W]
    cut = (2 * xx + yy).astype(np.uint8)  # smooth: intra codes it far smaller
    frames = [*FRAMES[:3], cut, *FRAMES[3:]]
    units = encode_sequence(frames, MASK, key_interval=100)
    assert kinds(units)[3] == KIND_KEY
    for frame, got in zip(frames, decode_sequence(units), strict=True):
        assert_exact(frame, MASK, got)


def test_encoder_refuses_bad_input() -> None:
    enc = TemporalEncoder()
    with pytest.raises(CodecError):
        enc.encode(FRAMES[0].astype(np.uint16), MASK)
    with pytest.raises(CodecError):
        enc.encode(FRAMES[0], np.zeros((H, W), np.bool_))
    with pytest.raises(CodecError):
        enc.encode(FRAMES[0], MASK[:, :10])
    with pytest.raises(CodecError):
        TemporalEncoder(key_interval=0)


def decode_all_or_refuse(units: list[bytes]) -> None:
    dec = TemporalDecoder(max_pixels=1 << 16)
    for u in units:
        try:
            dec.decode(u)
        except CodecError:
            pass


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    which=st.integers(0, len(UNITS) - 1),
    cut=st.integers(0, 10_000),
    flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 7)), max_size=4),
)
def test_fuzz_only_codec_error(which: int, cut: int, flips: list[tuple[int, int]]) -> None:
    unit = bytearray(UNITS[which])
    for pos, bit in flips:
        unit[pos % len(unit)] ^= 1 << bit
    mutated = bytes(unit[: max(0, len(unit) - cut % (len(unit) + 1))] if cut % 3 else unit)
    units = list(UNITS)
    units[which] = mutated
    decode_all_or_refuse(units)


@settings(max_examples=30, deadline=None)
@given(data=st.binary(max_size=64))
def test_fuzz_garbage(data: bytes) -> None:
    decode_all_or_refuse([data, UNITS[0] + data, UNITS[1][:24] + data])


def test_every_truncation_of_a_delta_unit() -> None:
    unit = UNITS[1]
    for n in range(0, len(unit), max(1, len(unit) // 97)):
        dec = TemporalDecoder()
        dec.decode(UNITS[0])
        with pytest.raises(CodecError):
            dec.decode(unit[:n])
