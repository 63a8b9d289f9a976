"""De-interlacing: the seed's kernels exactly, field bookkeeping, borders, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from shared.vision.deinterlace import (
    DeinterlaceError,
    bob,
    interpolate_field,
    split_fields,
    weave,
)

INT = [-10, 14, -23, 69, 69, -23, 14, -10]
SINC = [-0.0986842, 0.138158, -0.230263, 0.690789, 0.690789, -0.230263, 0.138158, -0.0986842]


def mirror(i: int, n: int) -> int:
    """Reflect an out-of-range field row index without repeating the edge row."""
    if n == 1:
        return 0
    while i < 0 or i >= n:
        i = -i if i < 0 else 2 * (n - 1) - i
    return i


def reference(frame: np.ndarray, parity: int, taps: list[float], integer: bool) -> np.ndarray:
    """Pixel by pixel, as eq. (6)/(7) read: the straightforward reference."""
    h, w = frame.shape
    field = frame[parity::2].astype(np.int64)
    n = field.shape[0]
    out = frame.copy()
    for y in range(1 - parity, h, 2):
        k = (y - 1) // 2 if parity == 0 else y // 2 - 1  # missing row lies at field K + 1/2
        for x in range(w):
            acc = sum(t * field[mirror(k - 3 + j, n), x] for j, t in enumerate(taps))
            if integer:
                value = (acc + 50) // 100
            else:
                value = int(np.floor(acc + 0.5))
            out[y, x] = min(255, max(0, value))
    return out


@pytest.mark.parametrize("shape", [(16, 5), (17, 4), (9, 3), (2, 3)])
@pytest.mark.parametrize("parity", [0, 1])
def test_seed_int_is_bit_exact(shape: tuple[int, int], parity: int) -> None:
    frame = np.random.default_rng(shape[0] * 10 + parity).integers(0, 256, shape, np.uint8)
    expected = reference(frame, parity, INT, integer=True)
    assert np.array_equal(interpolate_field(frame, parity, "seed-int"), expected)


@pytest.mark.parametrize("parity", [0, 1])
def test_seed_sinc8_matches_eq6(parity: int) -> None:
    frame = np.random.default_rng(parity).integers(0, 256, (20, 7), np.uint8)
    got = interpolate_field(frame, parity, "seed-sinc8").astype(int)
    expected = reference(frame, parity, SINC, integer=False).astype(int)
    # eq. (6)'s printed coefficients are rounded to 6 digits: at most one level apart.
    assert np.max(np.abs(got - expected)) <= 1 and np.mean(got == expected) > 0.99


@pytest.mark.parametrize("method", ["seed-sinc8", "seed-int", "linear", "line-double"])
def test_kept_rows_exact_and_flat_stays_flat(method: str) -> None:
    frame = np.random.default_rng(1).integers(0, 256, (12, 6, 3), np.uint8)
    for parity in (0, 1):
        out = interpolate_field(frame, parity, method)
        assert out.shape == frame.shape and out.dtype == np.uint8
        assert np.array_equal(out[parity::2], frame[parity::2])
    flat = np.full((10, 4), 137, np.uint8)
    assert np.array_equal(interpolate_field(flat, 1, method), flat)


def test_seed_int_rounding_is_unbiased_on_a_ramp() -> None:
    ramp = np.repeat(np.arange(0, 200, 2, dtype=np.uint8)[:, None], 3, axis=1)  # rows 0..198
    out = interpolate_field(ramp, 0, "seed-int")
    inner = slice(9, 90, 2)  # away from the mirrored borders
    assert np.array_equal(out[inner], ramp[inner])  # midpoints of a linear ramp are exact


def test_fields_weave_and_bob_order() -> None:
    frame = np.random.default_rng(3).integers(0, 256, (11, 8), np.uint8)
    top, bottom = split_fields(frame)
    assert np.array_equal(weave(top, bottom), frame)
    first, second = bob(frame, "linear", "tff")
    assert np.array_equal(first[0::2], top) and np.array_equal(second[1::2], bottom)
    first_b, _ = bob(frame, "linear", "bff")
    assert np.array_equal(first_b[1::2], bottom)


def test_bad_input() -> None:
    with pytest.raises(DeinterlaceError, match="uint8"):
        interpolate_field(np.zeros((4, 4), np.float32), 0)
    with pytest.raises(DeinterlaceError, match="shape"):
        interpolate_field(np.zeros((1, 4), np.uint8), 0)
    with pytest.raises(DeinterlaceError, match="unknown method"):
        interpolate_field(np.zeros((4, 4), np.uint8), 0, "magic")
    with pytest.raises(DeinterlaceError, match="parity"):
        interpolate_field(np.zeros((4, 4), np.uint8), 2)
    with pytest.raises(DeinterlaceError, match="field order"):
        bob(np.zeros((4, 4), np.uint8), order="tbf")  # type: ignore[arg-type]
    with pytest.raises(DeinterlaceError, match="shapes differ"):
        weave(np.zeros((4, 4), np.uint8), np.zeros((2, 4), np.uint8))
