"""The temporal denoiser: noise falls on still pictures, moving parts are left alone."""

from __future__ import annotations

import numpy as np
import pytest

from shared.errors import InputError
from shared.vision.denoise import METHODS, DenoiseError, TemporalDenoiser, noise_sigma

H, W = 96, 128
SIGMA = 4.0


def _scene(seed: int = 1) -> np.ndarray:
    """A smooth, textured clean picture (float levels 40..200)."""
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    base = 120 + 50 * np.sin(x / 9.0) * np.cos(y / 13.0) + 20 * np.sin((x + y) / 5.0)
    return base


def _noisy(clean: np.ndarray, rng: np.random.Generator, sigma: float = SIGMA) -> np.ndarray:
    return np.asarray(np.clip(np.rint(clean + rng.normal(0, sigma, clean.shape)), 0, 255), np.uint8)


def _planes(y: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    c = np.full((y.shape[0] // 2, y.shape[1] // 2), 128, np.uint8)
    return y, c, c.copy()


@pytest.mark.parametrize("method", METHODS)
def test_static_noise_falls(method: str) -> None:
    rng = np.random.default_rng(0)
    clean = _scene()
    engine = TemporalDenoiser(method)
    for _ in range(20):
        out = engine(_planes(_noisy(clean, rng)))
    err_in = _noisy(clean, rng).astype(np.float64) - clean
    err_out = engine(_planes(_noisy(clean, rng)))[0].astype(np.float64) - clean
    # measured, settled at strength 0.8 (3x at full blend): the std falls by 1.66x
    # (temporal), 2.86x (temporal-ramp), 2.13x (temporal-pixel)
    factor = np.std(err_in) / np.std(err_out)
    assert factor >= {"temporal": 1.5, "temporal-ramp": 2.5, "temporal-pixel": 1.8}[method]
    assert abs(np.mean(err_out)) < 0.3  # no drift of the levels
    assert engine.sigmas[0] == pytest.approx(SIGMA, rel=0.2)  # the noise estimate
    assert out[0].dtype == np.uint8 and out[0].shape == (H, W)


def test_moving_edge_not_smeared() -> None:
    """A bright bar moving 6 px a picture: inside the bar's old and new places the output
    follows the current picture (no ghost of where it was)."""
    rng = np.random.default_rng(2)
    engine = TemporalDenoiser()
    for t in range(12):
        clean = np.full((H, W), 60.0)
        x0 = 10 + 6 * t
        clean[:, x0 : x0 + 12] = 190.0
        noisy = _noisy(clean, rng)
        out = engine(_planes(noisy))[0].astype(np.float64)
    moving = np.zeros((H, W), np.bool_)
    moving[:, x0 - 6 : x0] = True  # where the bar just was
    moving[:, x0 + 6 : x0 + 12] = True  # where it just arrived
    # the output is within the noise of the current truth there (a ghost would be ~130 off)
    assert np.max(np.abs(out[moving] - clean[moving])) < 6 * SIGMA
    assert np.mean(np.abs(out[moving] - noisy[moving])) < 0.5  # the current picture
    # and still denoised away from it
    still = np.zeros((H, W), np.bool_)
    still[:, : x0 - 20] = True
    assert np.std(out[still] - 60.0) < 0.6 * SIGMA


def test_scene_cut_resets() -> None:
    rng = np.random.default_rng(3)
    engine = TemporalDenoiser()
    for _ in range(5):
        engine(_planes(_noisy(_scene(), rng)))
    other = _noisy(255.0 - _scene(), rng)
    out = engine(_planes(other))
    assert engine.cuts == 1 and engine.pictures == 1
    assert np.array_equal(out[0], other)  # the cut picture goes out as it is
    engine.reset()
    assert engine.pictures == 0 and engine.sigmas == []


def test_first_picture_untouched_and_input_not_changed() -> None:
    rng = np.random.default_rng(4)
    engine = TemporalDenoiser()
    first = _planes(_noisy(_scene(), rng))
    out = engine(first)
    assert all(np.array_equal(a, b) for a, b in zip(out, first, strict=True))
    second = _planes(_noisy(_scene(), rng))
    kept = [p.copy() for p in second]
    out2 = engine(second)
    assert all(np.array_equal(a, b) for a, b in zip(second, kept, strict=True))
    assert [p.shape for p in out2] == [(H, W), (H // 2, W // 2), (H // 2, W // 2)]
    assert all(p.dtype == np.uint8 for p in out2)


def test_noise_free_pictures_pass_unchanged() -> None:
    engine = TemporalDenoiser()
    clean = np.asarray(np.rint(_scene()), np.uint8)
    for _ in range(4):
        out = engine(_planes(clean))
    assert np.array_equal(out[0], clean)


def test_noise_sigma_of_known_noise() -> None:
    rng = np.random.default_rng(5)
    clean = _scene()
    for sigma in (1.0, 3.0, 8.0):
        est, mad = noise_sigma(_noisy(clean, rng, sigma), _noisy(clean, rng, sigma), step=1)
        assert est == pytest.approx(sigma, rel=0.12), (sigma, est)
        assert mad == pytest.approx(sigma * 2 / np.sqrt(np.pi), rel=0.15)


def test_bad_input_refused() -> None:
    engine = TemporalDenoiser()
    with pytest.raises(DenoiseError, match="uint8"):
        engine((np.zeros((8, 8), np.float32),))
    with pytest.raises(DenoiseError, match="shape"):
        engine((np.zeros((8, 8, 3), np.uint8),))
    with pytest.raises(DenoiseError, match="tuple or list"):
        engine(np.zeros((8, 8), np.uint8))  # type: ignore[arg-type]
    with pytest.raises(DenoiseError, match="tuple or list"):
        engine(())
    engine((np.zeros((8, 8), np.uint8),))
    with pytest.raises(DenoiseError, match="reset"):
        engine((np.zeros((8, 10), np.uint8),))
    assert issubclass(DenoiseError, InputError)
    with pytest.raises(DenoiseError, match="unknown denoise method"):
        TemporalDenoiser("median")
    with pytest.raises(DenoiseError, match="strength"):
        TemporalDenoiser(strength=1.0)
    with pytest.raises(DenoiseError, match="sigma"):
        TemporalDenoiser(sigma=float("nan"))
