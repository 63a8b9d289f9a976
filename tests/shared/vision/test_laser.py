"""Laser spot detection on synthetic skin: sub-pixel centre, and the three refusals."""

from __future__ import annotations

import numpy as np
import pytest

from shared.vision.laser import SpotDetector, SpotError


def skin(rng: np.random.Generator, h: int = 240, w: int = 320) -> np.ndarray:
    """Textured skin-coloured background (BGR), with a white specular highlight."""
    base = np.array([140.0, 160.0, 205.0])  # B, G, R: skin is reddish but G, B stay high
    texture = rng.normal(0, 6, (h, w, 1)) + rng.normal(0, 3, (h, w, 3))
    img = base + texture
    yy, xx = np.mgrid[0:h, 0:w]
    highlight = 90 * np.exp(-((xx - 60) ** 2 + (yy - 50) ** 2) / (2 * 6.0**2))
    return np.clip(img + highlight[..., None], 0, 255)


def add_spot(
    img: np.ndarray, x: float, y: float, sigma: float = 2.5, gain: float = 120.0
) -> np.ndarray:
    yy, xx = np.mgrid[0 : img.shape[0], 0 : img.shape[1]]
    g = np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * sigma**2))
    out = img.copy()
    out[..., 2] += gain * g  # the laser adds red
    out[..., 1] -= 0.3 * gain * g
    out[..., 0] -= 0.3 * gain * g
    return np.clip(out, 0, 255)


@pytest.mark.parametrize("seed", range(5))
def test_subpixel_centre(seed: int) -> None:
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(100, 220), rng.uniform(80, 160)
    img = np.rint(add_spot(skin(rng), x, y, gain=45.0)).astype(np.uint8)
    spot = SpotDetector().find(img)
    assert abs(spot.x - x) < 0.15 and abs(spot.y - y) < 0.15


def test_missing_spot_is_refused() -> None:
    img = np.rint(skin(np.random.default_rng(1))).astype(np.uint8)
    with pytest.raises(SpotError, match="no laser spot"):
        SpotDetector().find(img)


def test_two_spots_are_ambiguous() -> None:
    rng = np.random.default_rng(2)
    img = add_spot(add_spot(skin(rng), 100, 100, gain=45.0), 200, 150, gain=42.0)
    with pytest.raises(SpotError, match="ambiguous"):
        SpotDetector().find(np.rint(img).astype(np.uint8))


def test_saturated_spot_is_refused() -> None:
    rng = np.random.default_rng(3)
    img = add_spot(skin(rng), 150, 120, sigma=4.0, gain=400.0)
    with pytest.raises(SpotError, match="saturated"):
        SpotDetector().find(np.rint(img).astype(np.uint8))


def test_wrong_image_kind() -> None:
    with pytest.raises(SpotError, match="colour"):
        SpotDetector().find(np.zeros((10, 10), np.uint8))
