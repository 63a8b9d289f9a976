"""The previous visit's frame aligned on the current one: known shifts and scales come
back, within 2 px on the simulated healing wound (the issue's aim), the wound's own change
left visible."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from physician_client.viewer.registration import Alignment, align, centroid, warp
from shared.errors import InputError


def _texture(seed: int = 0, shape: tuple[int, int] = (240, 320)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    grey = cv2.GaussianBlur((rng.random(shape) * 255).astype(np.uint8), (0, 0), 2.5)
    grey = cv2.normalize(grey, None, 0, 255, cv2.NORM_MINMAX)
    return np.dstack([grey, (grey * 0.8).astype(np.uint8), (grey * 0.6).astype(np.uint8)])


def _disc(shape: tuple[int, int], centre: tuple[int, int], radius: int) -> np.ndarray:
    mask = np.zeros(shape, np.uint8)
    cv2.circle(mask, centre, radius, 255, -1)
    return mask


def _shifted(image: np.ndarray, dx: float, dy: float) -> np.ndarray:
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    h, w = image.shape[:2]
    return np.asarray(cv2.warpAffine(image, m, (w, h), borderMode=cv2.BORDER_REFLECT))


def test_a_known_shift_comes_back() -> None:
    current = _texture()
    mask = _disc(current.shape[:2], (160, 120), 30)
    previous = _shifted(current, 11, -6)  # the rig stood elsewhere last time
    prev_mask = _disc(current.shape[:2], (160 + 11 + 4, 120 - 6), 36)  # grown, off-centre
    found = align(previous, prev_mask, current, mask)
    assert found.method == "roi-centroid+ecc"
    dx, dy = found.translation
    assert abs(dx + 11) < 0.2 and abs(dy - 6) < 0.2
    back = warp(previous, found, (320, 240))
    inner = (slice(30, 210), slice(40, 280))
    assert np.abs(back[inner].astype(int) - current[inner].astype(int)).mean() < 1.5
    rough = align(previous, prev_mask, current, mask, refine=False)
    assert rough.method == "roi-centroid" and abs(rough.translation[0] + 11) > 3


def test_the_distance_sets_the_scale() -> None:
    current = _texture(1)
    mask = _disc(current.shape[:2], (150, 110), 25)
    s = 600.0 / 630.0  # last time 630 mm away: everything looked smaller by this
    # previous pixel p = s * (q - c) + c for current pixel q (about the wound's centre c)
    m = np.float32([[s, 0, (1 - s) * 150], [0, s, (1 - s) * 110]])
    previous = cv2.warpAffine(current, m, (320, 240), flags=cv2.INTER_LINEAR)
    prev_mask = cv2.warpAffine(mask, m, (320, 240), flags=cv2.INTER_NEAREST)
    found = align(previous, prev_mask, current, mask, scale=1 / s)
    assert found.scale == pytest.approx(1 / s)
    back = warp(previous, found, (320, 240))
    inner = (slice(60, 160), slice(80, 220))
    assert np.abs(back[inner].astype(int) - current[inner].astype(int)).mean() < 3.0


def test_simulated_healing_wound_within_2px() -> None:
    """Two visits of the simulated patient, the wound healing from one side (centroid moves)
    and the rig placed differently: the skin comes back within 2 px on every camera."""
    from shared.sim.scene import PHOTO, Patient, Wound, capture

    skin = {"shape": "plane", "distance_mm": 600.0, "tilt_deg": (6.0, -4.0)}
    before = capture(Patient(**skin, wound=Wound(radius_mm=15.0)), exposure=PHOTO,
                     supersample=1, seed=1)  # fmt: skip
    after = capture(Patient(**skin, wound=Wound(centre=(30.0, 6.0), radius_mm=11.0)),
                    exposure=PHOTO, supersample=1, seed=2)  # fmt: skip
    assert after.area_mm2 < before.area_mm2
    shift = (9.0, -5.0)
    for old, new in zip(before.views, after.views, strict=True):
        previous = _shifted(old.image, *shift)
        prev_mask = _shifted(old.wound_mask.astype(np.uint8) * 255, *shift)
        found = align(previous, prev_mask, new.image, new.wound_mask)
        dx, dy = found.translation
        assert np.hypot(dx + shift[0], dy + shift[1]) < 2.0, found.to_json()
        moved = _bool(warp(prev_mask, found, (640, 480)))
        grew = moved & ~new.wound_mask  # the healed part stays visible after alignment
        assert grew.sum() > 0.3 * moved.sum()


def _bool(mask: np.ndarray) -> np.ndarray:
    return np.asarray(mask > 127)


def test_edges() -> None:
    image = _texture(2)
    empty = np.zeros(image.shape[:2], np.uint8)
    mask = _disc(image.shape[:2], (100, 100), 20)
    assert align(image, empty, image, mask).method == "identity"
    assert centroid(empty) is None and centroid(mask) == pytest.approx((100.0, 100.0))
    with pytest.raises(InputError, match="not plausible"):
        align(image, mask, image, mask, scale=3.0)
    with pytest.raises(InputError, match="its frame's size"):
        align(image, mask[:10], image, mask)
    with pytest.raises(InputError, match=r"\(H, W\)"):
        align(image, np.zeros((4, 4, 3)), image, mask)
    out = warp(image, Alignment(1.0, (0.0, 0.0), (500.0, 0.0)), (320, 240))
    assert out.shape == image.shape and not out[:, :200].any()  # uncovered: 0
