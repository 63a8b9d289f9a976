"""Synthetic 4:2:0 clips for the lossy coder's tests: textured, moving, with a scene cut."""

from __future__ import annotations

import cv2
import numpy as np

from shared.codec.lossy import Planes


def texture(h: int, w: int, seed: int, blur: float = 3.0, tiles: int = 24) -> np.ndarray:
    """A smooth random texture with some edges, (h, w) float in 0..255."""
    rng = np.random.default_rng(seed)
    base = cv2.GaussianBlur(rng.random((h, w)) * 255, (0, 0), blur)
    base = (base - base.min()) / (np.ptp(base) + 1e-9) * 200 + 20
    yy, xx = np.mgrid[:h, :w]
    base[(yy // tiles + xx // tiles) % 2 == 0] += 20
    return np.clip(base, 0, 255)


def clip(
    n: int, h: int = 76, w: int = 100, cut_at: int | None = None, speed: float = 1.25
) -> list[Planes]:
    """``n`` pictures panning over a texture (``speed`` samples per picture, sub-sample
    steps), a new scene from ``cut_at`` on."""
    big = texture(h + 64, w + 64, 1)
    other = 255 - texture(h + 64, w + 64, 2, blur=1.5, tiles=7)
    out = []
    for i in range(n):
        src = other if cut_at is not None and i >= cut_at else big
        m = np.float32([[1, 0, -(speed * i % 32)], [0, 1, -(0.5 * speed * i % 32)]])
        y = cv2.warpAffine(src.astype(np.float32), m, (w + 32, h + 32))[:h, :w]
        y = np.clip(np.round(y), 0, 255).astype(np.uint8)
        u = cv2.resize(y, (w // 2, h // 2), interpolation=cv2.INTER_AREA) // 2 + 64
        v = 255 - u
        out.append([y, u.astype(np.uint8), v.astype(np.uint8)])
    return out


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b) ** 2))
    return 10 * np.log10(255**2 / max(mse, 1e-12))
