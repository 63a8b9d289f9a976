"""The live composite decoder: it starts at a key unit, notices gaps and damage, resyncs."""

from __future__ import annotations

import numpy as np
import pytest

from shared.codec.composite import CompositeDecoder, CompositeEncoder
from shared.codec.lossless import CodecError
from shared.codec.stream import StreamDecoder, composite_frame_number

W, H, GOP = 64, 48, 6  # x264's key units come more often than GOP asks


@pytest.fixture(scope="module")
def units() -> list[tuple[bytes, bool]]:
    rng = np.random.default_rng(11)
    yy, xx = np.mgrid[0:H, 0:W]
    mask = (yy - 24) ** 2 + (xx - 32) ** 2 < 100
    enc = CompositeEncoder(W, H, codec="x264", qp=32, gop=GOP, bframes=0)
    out = []
    for k in range(20):
        y = ((xx + yy * 2 + k) % 200 + 20).astype(np.uint8)
        y = np.clip(y.astype(np.int16) + rng.integers(-3, 4, y.shape), 0, 255).astype(np.uint8)
        planes = [y, np.full((H // 2, W // 2), 120, np.uint8), np.full((H // 2, W // 2), 130,
                                                                       np.uint8)]  # fmt: skip
        out += [(u.data, u.key) for u in enc.encode(planes, mask)]
    out += [(u.data, u.key) for u in enc.flush()]
    assert out[0][1] and sum(k for _, k in out) >= 3
    return out


def _next_key(units: list[tuple[bytes, bool]], after: int) -> int:
    return next(i for i, (_, key) in enumerate(units) if i > after and key)


def test_frame_number(units: list[tuple[bytes, bool]]) -> None:
    assert [composite_frame_number(d) for d, _ in units] == list(range(len(units)))
    with pytest.raises(CodecError, match="too short"):
        composite_frame_number(b"TC\x01")
    with pytest.raises(CodecError, match="bad magic"):
        composite_frame_number(b"XY" + bytes(20))


def test_joins_at_a_key_unit_and_matches_the_full_decode(units: list[tuple[bytes, bool]]) -> None:
    full = CompositeDecoder()
    reference = [full.decode(d).planes for d, _ in units]
    dec = StreamDecoder()
    got = {}
    key = _next_key(units, 1)
    for i, (data, is_key) in enumerate(units[2:], start=2):  # joined after a key unit
        picture = dec.decode(data, is_key, 100 + i)
        if picture is not None:
            got[i] = picture
    assert min(got) == key and len(got) == len(units) - key
    assert dec.counts.waiting == key - 2 and dec.counts.gaps == dec.counts.errors == 0
    for i, picture in got.items():
        assert picture.index == 100 + i and picture.frame == i
        assert all(np.array_equal(a, b) for a, b in zip(picture.planes, reference[i], strict=True))
        assert picture.mask is not None  # the key unit carried the ROI mask


def test_a_gap_waits_for_the_next_key_unit(units: list[tuple[bytes, bool]]) -> None:
    dec = StreamDecoder()
    assert dec.decode(*units[0], 0) is not None and dec.synced
    assert dec.decode(*units[1], 1) is not None
    key = _next_key(units, 3)
    assert key > 3 and not units[3][1]
    assert dec.decode(*units[3], 3) is None  # unit 2 never came
    assert dec.lost_sync and not dec.synced and dec.counts.gaps == 1
    for i in range(4, key):
        assert dec.decode(*units[i], i) is None and not dec.lost_sync  # still waiting
    picture = dec.decode(*units[key], key)
    assert picture is not None and picture.key and not dec.lost_sync
    assert dec.counts.resyncs == 2


def test_damage_is_an_error_then_a_resync(units: list[tuple[bytes, bool]]) -> None:
    dec = StreamDecoder()
    dec.decode(*units[0], 0)
    data, key = units[1]
    damaged = data[:-5] + bytes([data[-5] ^ 0xFF]) + data[-4:]
    assert dec.decode(damaged, key, 1) is None and dec.lost_sync and dec.counts.errors == 1
    assert dec.decode(b"junk", False, 2) is None and dec.counts.errors == 2
    key = _next_key(units, 2)
    assert dec.decode(*units[key], key) is not None
