"""Fuzzing the lossy and composite decoders: mutated units (checksums made right again, so
the range decoder itself meets the garbage), truncations and random bytes raise CodecError
or give a picture of the right size, never another exception, with bounded work; the
decoder stays usable.

Work is counted, not timed: the memory a decode sets up (tracemalloc's peak: the pictures and
references it allocates, which its work grows with) is bounded, the same on any machine
however loaded. A CPU-time backstop catches a loop that allocates nothing."""

from __future__ import annotations

import struct
import time
import tracemalloc
import zlib

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.codec import framecoder
from shared.codec.composite import CompositeDecoder, CompositeEncoder
from shared.codec.lossless import CodecError
from shared.codec.lossy import (
    _HEAD,
    FLAG_DEBLOCK,
    KIND_I,
    MAGIC,
    OVERRUN_SLACK,
    VERSION,
    SeedDecoder,
    SeedEncoder,
)
from shared.codec.rangecoder import min_bytes_read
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


#: Most bytes one fuzzed decode may allocate at its peak. A valid 64x48 unit takes ~0.25 MB;
#: a mutated header may claim a larger picture the unit's bytes still pay for (a few MB); a
#: decoder that took a 4096x4096 claim from a 470-byte unit would set up ~43 MB.
WORK_BYTES = 24 << 20
#: CPU seconds a decode may take at most (~2-20 ms here): a backstop, not the measure.
CPU_BACKSTOP_S = 20.0


def _check(dec: SeedDecoder | CompositeDecoder, data: bytes) -> None:
    tracemalloc.start()
    t0 = time.process_time()
    try:
        out = dec.decode(data)
    except CodecError:
        pass
    else:  # a mutation may make another valid unit: the picture is the size it says
        w, h = struct.unpack_from(">HH", data, 18 if data[:2] == b"TV" else 13)
        assert out.planes[0].shape == (h, w) and out.planes[1].shape == (h // 2, w // 2)
    finally:
        cpu = time.process_time() - t0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    assert peak < WORK_BYTES, peak
    assert cpu < CPU_BACKSTOP_S, cpu


def test_the_work_count_sees_a_large_picture() -> None:
    """The measure can fail: a valid unit of a larger picture sets up more than a 64x48 one."""
    small = SeedEncoder(64, 48, qp=30).encode(FRAMES[0])[0].data
    frame = [np.tile(p, (8, 8)) for p in FRAMES[0]]  # 512x384
    large = SeedEncoder(512, 384, qp=30).encode(frame)[0].data
    peaks = []
    for data in (small, large):
        dec = SeedDecoder()
        dec.decode(small)  # compiled and warm
        tracemalloc.start()
        dec.decode(data)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
    assert peaks[0] < 1 << 20 and peaks[1] > 8 * peaks[0], peaks  # 64 times the pixels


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


def _claim(w: int, h: int, payload: bytes) -> bytes:
    """An I unit whose header claims ``w`` x ``h`` around ``payload`` (checksum right)."""
    head = _HEAD.pack(MAGIC, VERSION, KIND_I, 0, 0, 0, 30, FLAG_DEBLOCK, w, h, len(payload))
    return _reseal(bytearray(head + payload + b"\0\0\0\0"))


def test_a_short_payload_claiming_a_large_picture_stops_where_it_runs_out() -> None:
    """A ~1 KB I unit claiming 8192x4096 (131,072 macroblocks) passes the length floor (its
    adapted decisions may be that cheap) but is refused having decoded only the macroblocks
    its bytes hold (0-14,000 here), not the whole picture (each took ~1.2 s CPU before, now
    milliseconds). Work counted in macroblocks; the count is shown able to fail."""
    w, h = 8192, 4096
    total = (w // 16) * (h // 16)
    decisions = total * framecoder.I_MB_MIN_DECISIONS
    n = max(1, min_bytes_read(decisions, framecoder.N_CONTEXTS) - OVERRUN_SLACK)
    assert n < 2000  # small input, large claim
    rng = np.random.default_rng(7)
    dec = SeedDecoder()
    for payload in (b"\0" * n, b"\xff" * n, b"\x80" * n, rng.bytes(n), rng.bytes(3 * n)):
        t0 = time.process_time()
        with pytest.raises(CodecError):
            dec.decode(_claim(w, h, payload))
        assert dec.macroblocks < total // 4, dec.macroblocks
        assert time.process_time() - t0 < CPU_BACKSTOP_S
    # the count sees a whole picture: a valid 512x384 unit decodes all its 768 macroblocks
    frame = [np.tile(p, (8, 8)) for p in FRAMES[0]]
    dec.decode(SeedEncoder(512, 384, qp=30).encode(frame)[0].data)
    assert dec.macroblocks == 32 * 24
