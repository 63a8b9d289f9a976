"""Decoding a stored frame from its key unit (``shared.codec.frames.decode_run``) skips the
lossless ROI layer of the units before it (``CompositeDecoder.decode(exact=False)``: with
the x264 layer nothing later depends on it) and gives exactly what decoding every unit in
full gives: planes and mask, with masks that change, lapse and are carried by earlier units."""

from __future__ import annotations

import numpy as np
import pytest

from shared.codec.composite import Codec, CompositeDecoder, CompositeEncoder
from shared.codec.frames import decode_run
from shared.codec.lossy import MissingReference

W, H = 96, 64


def _units(codec: Codec) -> tuple[list[bytes], list[bool]]:
    rng = np.random.default_rng(3)
    yy, xx = np.mgrid[0:H, 0:W]
    enc = CompositeEncoder(W, H, codec=codec, qp=30, gop=6, bframes=0)
    units = []
    for k in range(14):
        mask = (
            None if k % 5 == 4 else ((yy - 30 - k // 3) ** 2 / 15**2 + (xx - 48) ** 2 / 25**2) <= 1
        )
        y = np.clip((xx + yy + 3 * k) % 256 + rng.integers(-5, 6, (H, W)), 0, 255).astype(np.uint8)
        u = np.full((H // 2, W // 2), 100 + k, np.uint8)
        units += enc.encode([y, u, np.full((H // 2, W // 2), 140, np.uint8)], mask)
    units += enc.flush()
    return [u.data for u in units], [u.key for u in units]


@pytest.mark.parametrize("codec", ["x264", "seed"])
def test_same_as_decoding_every_unit(codec: Codec) -> None:
    data, keys = _units(codec)
    full = CompositeDecoder()
    reference = [full.decode(d) for d in data]
    assert sum(keys) >= 2
    for k in range(len(data)):
        start = max(i for i in range(k + 1) if keys[i])
        planes, mask = decode_run(data[start : k + 1])
        want = reference[k]
        assert all(np.array_equal(a, b) for a, b in zip(planes, want.planes, strict=True)), k
        assert (mask is None) == (want.mask is None), k
        assert mask is None or want.mask is None or np.array_equal(mask, want.mask), k


def test_skipped_units_still_need_their_references() -> None:
    data, keys = _units("x264")
    dec = CompositeDecoder()
    with pytest.raises(MissingReference):
        dec.decode(data[1], exact=False)  # no key unit before it
    picture = dec.decode(data[0], exact=False)
    assert picture.mask is None  # skipped: lossy only
    assert dec.decode(data[1]).mask is not None  # the mask it carried, decoded when needed
