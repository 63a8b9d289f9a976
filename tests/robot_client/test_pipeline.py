"""Per-camera encoding (exact ROI schedule, indices), distance against the sim's truth, ROI."""

from __future__ import annotations

import numpy as np
import pytest

from robot_client.pipeline import (
    CameraEncoder,
    SetEncoder,
    centred_ellipse,
    default_roi,
    measure_distance,
    roi_from_polygon,
)
from robot_client.sources import Picture, SimSource
from shared.codec.composite import CompositeDecoder
from shared.errors import InputError
from tests.robot_client.conftest import LASER_EVERY, SIM_SIZE

W, H = SIM_SIZE


def _grey(index: int = 0, camera: int = 1, laser_on: bool = False) -> Picture:
    y = np.full((H, W), 120, np.uint8)
    c = np.full((H // 2, W // 2), 128, np.uint8)
    return Picture((y, c, c.copy()), 1000.0 + index, camera, index, laser_on)


def _box() -> np.ndarray:
    mask = np.zeros((H, W), np.bool_)
    mask[100:140, 150:210] = True
    return mask


def _photo_sets(sim: SimSource, count: int) -> list[list[Picture]]:
    """``count`` sets of photographs (laser frames skipped), source indices kept."""
    out: list[list[Picture]] = []
    k = 0
    while len(out) < count:
        pictures = sim.frame(k, captured_at=2000.0 + k)
        if not pictures[0].laser_on:
            out.append(pictures)
        k += 1
    return out


def test_x264_units_in_order_exact_roi_on_schedule(sim: SimSource) -> None:
    mask = _box()
    enc = CameraEncoder(2, W, H, fps=10.0, gop=4, exact_every=2)
    assert enc.stream == "camera-2" and enc.codec == "x264"
    sets = _photo_sets(sim, 6)
    units = []
    for pictures in sets:
        got = enc.encode(pictures[1], mask)
        assert len(got) == 1  # no B pictures: one unit per picture, at once
        units.extend(got)
    units.extend(enc.flush())
    assert [u.index for u in units] == [s[1].index for s in sets]  # source indices
    assert [u.captured_at for u in units] == [s[1].captured_at for s in sets]
    assert {u.stream for u in units} == {"camera-2"}
    assert [u.key for u in units] == [True, False, False, False, True, False]
    assert enc.stats.exact_pictures == 3  # pictures 0, 2, 4
    dec = CompositeDecoder()
    for n, (unit, pictures) in enumerate(zip(units, sets, strict=True)):
        frame = dec.decode(unit.data)
        if n % 2 == 0:
            assert frame.mask is not None and np.array_equal(frame.mask, mask)
            src = pictures[1].planes[0]
            np.testing.assert_array_equal(frame.planes[0][mask], src[mask])  # exact
        else:
            assert frame.mask is None


def test_request_key_forces_key_with_exact_roi(sim: SimSource) -> None:
    enc = CameraEncoder(1, W, H, fps=10.0, gop=50)
    sets = _photo_sets(sim, 4)
    first = enc.encode(sets[0][0], _box())[0]
    assert first.key and enc.stats.exact_pictures == 1  # picture 0 carries the exact ROI
    assert not enc.encode(sets[1][0], _box())[0].key
    enc.request_key()
    forced = enc.encode(sets[2][0], _box())[0]
    assert forced.key and enc.stats.exact_pictures == 2
    assert not enc.encode(sets[3][0], None)[0].key


def test_exact_schedule_shifted_and_restarted_by_a_key() -> None:
    mask = _box()
    enc = CameraEncoder(1, W, H, fps=10.0, gop=50, exact_every=3, exact_offset=1)
    exact = []
    for n in range(10):
        before = enc.stats.exact_pictures
        if n == 6:
            enc.request_key()  # the schedule restarts here, shifted as before
        enc.encode(_grey(n), mask)
        exact.append(enc.stats.exact_pictures > before)
    # picture 0 (the start), then 1, 4 (the shift); 6 (the forced key), then 7 (its shift)
    assert [n for n, e in enumerate(exact) if e] == [0, 1, 4, 6, 7]
    with pytest.raises(InputError, match="exact_offset"):
        CameraEncoder(1, W, H, fps=10.0, exact_every=3, exact_offset=3)


def test_encoder_refusals() -> None:
    enc = CameraEncoder(1, W, H, fps=10.0)
    with pytest.raises(InputError, match="camera 2"):
        enc.encode(_grey(camera=2), None)
    enc.encode(_grey(index=5), None)
    with pytest.raises(InputError, match="out of order"):
        enc.encode(_grey(index=5), None)


def test_seed_layer_selectable() -> None:
    enc = CameraEncoder(1, 64, 48, fps=10.0, codec="seed")
    y = np.random.default_rng(0).integers(0, 256, (48, 64), np.uint8)
    c = np.full((24, 32), 128, np.uint8)
    mask = np.zeros((48, 64), np.bool_)
    mask[10:30, 20:40] = True
    units = enc.encode(Picture((y, c, c.copy()), 5.0, 1, 0, False), mask)
    units += enc.encode(Picture((y, c, c.copy()), 5.1, 1, 1, False), mask)
    units += enc.flush()
    assert [u.index for u in units] == [0, 1] and units[0].key
    frame = CompositeDecoder().decode(units[0].data)
    np.testing.assert_array_equal(frame.planes[0][mask], y[mask])


def test_set_encoder(sim: SimSource) -> None:
    encoders = SetEncoder.for_source(4, W, H, 10.0, gop=10)
    (pictures,) = _photo_sets(sim, 1)
    encoders.rois = [_box(), None, _box(), None]
    units = encoders.encode(pictures)
    assert [u.stream for u in units] == ["camera-1", "camera-2", "camera-3", "camera-4"]
    assert [e.stats.exact_pictures for e in encoders.encoders] == [1, 0, 1, 0]


# ---------------------------------------------------------------------------- distance


def test_distance_against_sim_truth(sim: SimSource) -> None:
    for k in (LASER_EVERY - 1, 3 * LASER_EVERY - 1, 5 * LASER_EVERY - 1):
        pictures = sim.frame(k, captured_at=1234.5)
        assert all(p.laser_on for p in pictures)
        truth = sim.truth
        assert truth is not None
        got = measure_distance(pictures, sim.rig)
        assert got is not None
        assert got["distance_mm"] == pytest.approx(truth["distance_mm"], abs=2.0)
        lo, hi = got["interval_mm"]
        assert lo < got["distance_mm"] < hi
        assert lo - 1.0 <= truth["distance_mm"] <= hi + 1.0
        assert got["measured_at"] == 1234.5 and got["confidence"] == 0.99
        assert got["method"] == "student-t"  # the sim rig has no error model
        assert len(got["per_camera_mm"]) == 4 and all(h is not None for h in got["per_camera_mm"])
        for found, true in zip(got["spots_px"], truth["spot_px"], strict=True):
            assert np.hypot(found[0] - true[0], found[1] - true[1]) < 0.5


def test_distance_none_without_spot(sim: SimSource) -> None:
    assert measure_distance(sim.frame(0), sim.rig) is None  # photographs: laser off
    blank = [_grey(camera=c, laser_on=True) for c in range(1, 5)]
    assert measure_distance(blank, sim.rig) is None  # laser frame, no spot found


def test_distance_with_a_camera_missing_the_spot(sim: SimSource) -> None:
    pictures = sim.frame(LASER_EVERY - 1)
    pictures[3] = _grey(index=pictures[0].index, camera=4, laser_on=True)
    got = measure_distance(pictures, sim.rig)
    assert got is not None and got["per_camera_mm"][3] is None
    assert sim.truth is not None
    assert got["distance_mm"] == pytest.approx(sim.truth["distance_mm"], abs=2.0)


# ---------------------------------------------------------------------------- ROI


def test_default_roi_finds_the_sim_wound(sim: SimSource) -> None:
    pictures = sim.frame(0)
    for pic, truth in zip(pictures, sim.wound_masks, strict=True):
        mask, how = default_roi(pic)
        assert how == "wound-segmentation"
        assert mask.shape == (H, W) and mask.dtype == np.bool_
        assert (mask & truth).sum() >= 0.95 * truth.sum()  # covers the wound
        assert truth.sum() < mask.sum() < 0.25 * mask.size  # a margin, not the picture


def test_default_roi_falls_back_to_an_ellipse() -> None:
    mask, how = default_roi(_grey())
    assert how == "centred-ellipse"
    assert mask.mean() == pytest.approx(0.25, abs=0.01)
    assert mask[H // 2, W // 2] and not mask[0, 0]
    assert centred_ellipse(64, 48).mean() == pytest.approx(0.25, abs=0.02)


def test_roi_from_polygon() -> None:
    mask = roi_from_polygon([(10, 10), (29, 10), (29, 29), (10, 29)], 64, 48)
    assert mask.shape == (48, 64) and mask.sum() == 400
    with pytest.raises(InputError):
        roi_from_polygon([(1, 1), (2, 2)], 64, 48)
    with pytest.raises(InputError):
        roi_from_polygon([(1, 1), (2, float("nan")), (3, 1)], 64, 48)
    with pytest.raises(InputError):
        roi_from_polygon([(100, 100), (120, 100), (120, 120)], 64, 48)  # outside
