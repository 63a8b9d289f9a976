"""Fuzzing the lossy and composite decoders: mutated units (checksums made right again, so
the range decoder itself meets the garbage), truncations and random bytes raise CodecError
or give a picture of the right size, never another exception, in bounded time (CPU time,
which a loaded machine does not stretch); the decoder stays usable."""

from __future__ import annotations

import struct
import time
import zlib

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.codec.composite import CompositeDecoder, CompositeEncoder
from shared.codec.lossless import CodecError
from shared.codec.lossy import SeedDecoder, SeedEncoder
from tests.shared.codec.lossy_clips import clip

FRAMES = clip(4, h=48, w=64)


def _units() -> list[bytes]:
    enc = SeedEncoder(64, 48, qp=30)
    out = []
    for f in FRAMES:
        out += [u.data for u in enc.encode(f)]
    return out + [u.data for u in enc.flush()]


UNITS = _units()
MASK = np.zeros((48, 64), bool)
MASK[10:40, 8:50] = True


def _composite() -> list[bytes]:
    enc = CompositeEncoder(64, 48, qp=30)
    out = []
    for f in FRAMES:
        out += [u.data for u in enc.encode(f, MASK)]
    return out + [u.data for u in enc.flush()]


COMPOSITE = _composite()


def _reseal(data: bytearray) -> bytes:
    """Make the trailing CRC-32 right for the mutated bytes."""
    body = bytes(data[:-4])
    return body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)


def _check(dec: SeedDecoder | CompositeDecoder, data: bytes) -> None:
    t0 = time.process_time()
    try:
        out = dec.decode(data)
    except CodecError:
        pass
    else:  # a mutation may make another valid unit: the picture is the size it says
        w, h = struct.unpack_from(">HH", data, 18 if data[:2] == b"TV" else 13)
        assert out.planes[0].shape == (h, w) and out.planes[1].shape == (h // 2, w // 2)
    assert time.process_time() - t0 < 2.0


def _primed(kind: type, upto: int = 1) -> SeedDecoder | CompositeDecoder:
    """A decoder that has decoded the units before ``upto`` (so it holds their references)."""
    dec = kind()
    for unit in (UNITS if kind is SeedDecoder else COMPOSITE)[: max(upto, 1)]:
        dec.decode(unit)
    return dec


@settings(max_examples=150, deadline=None)
@given(st.data())
def test_mutated_lossy_units(data: st.DataObject) -> None:
    which = data.draw(st.integers(0, len(UNITS) - 1))
    unit = bytearray(UNITS[which])
    for _ in range(data.draw(st.integers(1, 6))):
        pos = data.draw(st.integers(0, len(unit) - 5))
        unit[pos] = data.draw(st.integers(0, 255))
    dec = _primed(SeedDecoder, which)
    _check(dec, _reseal(unit))
    _check(dec, bytes(unit))
    # the decoder is still usable: the next key unit decodes as encoded
    assert np.array_equal(dec.decode(UNITS[0]).planes[0], SeedDecoder().decode(UNITS[0]).planes[0])


@settings(max_examples=100, deadline=None)
@given(st.data())
def test_mutated_composite_units(data: st.DataObject) -> None:
    which = data.draw(st.integers(0, len(COMPOSITE) - 1))
    unit = bytearray(COMPOSITE[which])
    for _ in range(data.draw(st.integers(1, 6))):
        pos = data.draw(st.integers(0, len(unit) - 5))
        unit[pos] = data.draw(st.integers(0, 255))
    _check(_primed(CompositeDecoder, which), _reseal(unit))


@settings(max_examples=100, deadline=None)
@given(st.binary(max_size=300), st.integers(0, 400))
def test_random_and_truncated_bytes(junk: bytes, cut: int) -> None:
    for kind, units in ((SeedDecoder, UNITS), (CompositeDecoder, COMPOSITE)):
        dec = _primed(kind)
        _check(dec, junk)
        _check(dec, units[1][:cut])
        _check(dec, units[1][:2] + junk)
