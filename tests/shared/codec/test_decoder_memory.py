"""Headers that claim a huge picture over a few bytes are refused before the decoders
allocate for the picture (issue 13: a 30-byte lossless stream claiming 8192x8191 made the
decoder allocate ~400 MB, a 34-byte lossy unit ~60 MB, before the truncation error).

The golden cases are in ``tests/data/codec-corpus`` (lossless streams) and its ``lossy``
folder (access units and composite units); the peak is measured with :mod:`tracemalloc`,
which sees every NumPy buffer the decoders allocate in Python.
"""

from __future__ import annotations

import re
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from shared.codec import lossless
from shared.codec.composite import CompositeDecoder, CompositeEncoder
from shared.codec.lossless import CodecError
from shared.codec.lossy import SeedDecoder, SeedEncoder

CORPUS = Path(__file__).parents[2] / "data" / "codec-corpus"
#: Far below any claimed picture (the smallest claim below is 33 Mpx): a refusal that
#: allocates for the picture shows up as tens or hundreds of megabytes.
PEAK_LIMIT = 4 * 1024 * 1024

Decode = Callable[[bytes], object]
GOLDEN: list[tuple[str, Callable[[], Decode], str]] = [
    # 8192x8191 gray, whole-image ROI, one plane of 4 bytes (30 bytes in all)
    ("huge-claim-tiny-payload.bin", lambda: lossless.decode, "needs at least"),
    # 8192x8191 gray, a 4-byte ROI bitmap (24 bytes)
    ("huge-claim-tiny-roi-bitmap.bin", lambda: lossless.decode, "ROI bitmap .* needs at least"),
    # an 8192x4096 I picture with a 4-byte payload (34 bytes)
    ("lossy/huge-i-picture-tiny-payload.bin", lambda: SeedDecoder().decode, "needs at least"),
    # an 8192x8192 composite key unit whose ROI mask is 4 bytes (37 bytes)
    ("lossy/huge-composite-mask-tiny.bin", lambda: CompositeDecoder().decode, "needs at least"),
]


def _peak_of_refusal(decode: Decode, data: bytes) -> tuple[int, CodecError]:
    """The traced allocation peak while ``decode(data)`` raises, and the error."""
    tracemalloc.start()
    try:
        tracemalloc.reset_peak()
        try:
            decode(data)
        except CodecError as exc:
            error = exc
        else:
            pytest.fail("the hostile input decoded")
        return tracemalloc.get_traced_memory()[1], error
    finally:
        tracemalloc.stop()


@pytest.mark.parametrize(("name", "decoder", "message"), GOLDEN, ids=[g[0] for g in GOLDEN])
def test_huge_claims_over_tiny_payloads_are_refused_before_allocating(
    name: str, decoder: Callable[[], Decode], message: str
) -> None:
    data = (CORPUS / name).read_bytes()
    assert len(data) < 40
    peak, error = _peak_of_refusal(decoder(), data)
    assert peak < PEAK_LIMIT, f"{name}: {peak / 1e6:.0f} MB allocated before the refusal"
    assert str(error).startswith(("truncated", "corrupt")), str(error)
    assert re.search(message, str(error)), str(error)


def test_the_floor_is_below_the_cheapest_real_streams() -> None:
    """Flat pictures under an all-ones ROI bitmap are the cheapest streams the coders write
    (each decision near the adaptive probability's limit): they still decode."""
    flat = np.full((1024, 1536), 77, np.uint8)
    everywhere = np.ones(flat.shape, np.bool_)
    for options in (
        lossless.LosslessOptions(),
        lossless.LosslessOptions(joint=True),
        lossless.LosslessOptions(estimate="ml"),
        lossless.LosslessOptions(joint=True, joint_alphabet="full"),
    ):
        for roi in (None, everywhere, (0, 0, 1536, 1024)):
            got = lossless.decode(lossless.encode(flat, roi, options))
            assert np.array_equal(got.image, flat)
    layer = lossless.encode_masked([flat], [everywhere])
    assert np.array_equal(lossless.decode_masked(layer, [everywhere])[0], flat)


def _flat(w: int, h: int) -> list[np.ndarray]:
    return [np.full((h, w), 128, np.uint8)] + [np.full((h // 2, w // 2), 128, np.uint8)] * 2


def test_the_floor_is_below_the_cheapest_real_units() -> None:
    """A flat I picture (every macroblock at its cheapest syntax) and a composite key unit
    whose ROI is the whole picture still decode."""
    unit = SeedEncoder(4096, 2048, qp=30, gop=1, bframes=0).encode(_flat(4096, 2048))[0]
    assert SeedDecoder().decode(unit.data).planes[0].shape == (2048, 4096)
    enc = CompositeEncoder(1024, 2048, qp=30)
    units = enc.encode(_flat(1024, 2048), np.ones((2048, 1024), np.bool_)) + enc.flush()
    dec = CompositeDecoder()
    for u in units:
        assert dec.decode(u.data).planes[0].shape == (2048, 1024)
