"""Snapping the network's wound outline to the photograph's edges (:func:`snap`): on the
simulated photograph the network's mask of a small wound falls inside the edge; snapped, the
outline's pixels agree with the truth within a few per cent and never leave the ROI."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from shared.sim.scene import PHOTO, Patient, capture, healing
from shared.wound.segment import SegmentationError, segment, snap


@pytest.fixture(scope="module")
def view():  # type: ignore[no-untyped-def]
    patient = Patient(distance_mm=600.0, tilt_deg=(6.0, -4.0), wound=healing(0.0))
    return capture(patient, exposure=PHOTO, supersample=1, seed=3).views[0]


def _roi(mask: np.ndarray, px: int = 13) -> np.ndarray:
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1))
    return np.asarray(cv2.dilate(mask.astype(np.uint8), kernel) > 0)


def test_snapped_outline_matches_the_truth(view) -> None:  # type: ignore[no-untyped-def]
    truth = view.wound_mask
    seg = segment(view.image)
    roi = _roi(seg)
    got = snap(view.image, roi, seg & roi)
    assert not (got & ~roi).any()
    assert seg.sum() < 0.9 * truth.sum()  # the network alone misses the edge
    assert abs(int(got.sum()) - int(truth.sum())) < 0.05 * truth.sum()
    assert (got & truth).sum() > 0.95 * truth.sum()


def test_nothing_to_snap_and_bad_input(view) -> None:  # type: ignore[no-untyped-def]
    empty = np.zeros(view.wound_mask.shape, bool)
    roi = _roi(view.wound_mask)
    assert not snap(view.image, roi, empty).any()
    with pytest.raises(SegmentationError, match="size"):
        snap(view.image, roi[:10], empty)
    with pytest.raises(SegmentationError, match="8-bit colour"):
        snap(view.image[..., 0], roi, empty)
