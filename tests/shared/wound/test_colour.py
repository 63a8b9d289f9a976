"""Colour analysis on the simulated photograph (tissue truth known): tissue classes agree
with the truth, normal skin grades 0, added periwound erythema raises the grade."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from shared.sim.scene import PHOTO, Card, Patient, Wound, capture, illuminant
from shared.wound.colour import (
    CARD_BGR,
    ColourError,
    infection_grade,
    normalise,
    normalise_visit,
    tissue_classes,
    white_balance,
)


@pytest.fixture(scope="module")
def view():  # type: ignore[no-untyped-def]
    return capture(Patient(distance_mm=300.0), exposure=PHOTO, seed=4).views[0]


def test_tissue_classes_match_the_truth(view) -> None:  # type: ignore[no-untyped-def]
    got = tissue_classes(view.image, view.wound_mask)
    inside = view.wound_mask
    # Sim labels: 1 granulation, 2 slough, 3 necrosis (the same numbering).
    agree = np.mean(got[inside] == view.tissue[inside])
    assert agree > 0.9
    for label in (1, 2, 3):
        assert np.any(got[inside] == label)


def test_redness_grade(view) -> None:  # type: ignore[no-untyped-def]
    px_per_mm = 900.0 / 300.0
    normal = infection_grade(view.image, view.wound_mask, px_per_mm)
    assert normal.grade == 0 and abs(normal.delta_a) < 3
    # Erythema: redden the skin within ~6 mm of the wound.
    dist = cv2.distanceTransform((~view.wound_mask).astype(np.uint8), cv2.DIST_L2, 5)
    red = view.image.astype(np.float64)
    zone = (dist > 0) & (dist < 6 * px_per_mm)
    red[zone, 1] *= 0.8
    red[zone, 0] *= 0.85
    inflamed = infection_grade(np.clip(red, 0, 255).astype(np.uint8), view.wound_mask, px_per_mm)
    assert inflamed.grade >= 2 and inflamed.erythema_index > normal.erythema_index


def test_white_balance_neutralises_a_cast(view) -> None:  # type: ignore[no-untyped-def]
    card = np.zeros(view.image.shape[:2], bool)
    card[10:40, 10:40] = True
    image = view.image.copy()
    image[card] = (200, 200, 200)
    cast = np.clip(image * np.array([0.8, 1.0, 1.15]), 0, 255).astype(np.uint8)
    fixed = white_balance(cast, card)
    assert np.ptp(fixed[card].mean(axis=0)) < 2
    with pytest.raises(ColourError, match="non-empty"):
        white_balance(cast, np.zeros_like(card))


def test_bad_input(view) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ColourError, match="empty"):
        tissue_classes(view.image, np.zeros(view.image.shape[:2], bool))
    with pytest.raises(ColourError, match="BGR"):
        tissue_classes(view.image[..., 0], view.wound_mask)
    with pytest.raises(ColourError, match="positive"):
        infection_grade(view.image, view.wound_mask, 0.0)


def test_infected_regions_are_found_and_graded_apart(view) -> None:  # type: ignore[no-untyped-def]
    """Two reddened patches of skin beside the wound: a strong one and a mild one, each its
    own region with its own grade; normal skin has none."""
    from shared.wound.colour import infected_regions

    px_per_mm = 900.0 / 300.0
    assert infected_regions(view.image, view.wound_mask, px_per_mm) == []
    dist = cv2.distanceTransform((~view.wound_mask).astype(np.uint8), cv2.DIST_L2, 5)
    ys, xs = np.nonzero(view.wound_mask)
    cx = int(xs.mean())
    red = view.image.astype(np.float64)
    zone = (dist > 0) & (dist < 8 * px_per_mm)
    cols = np.arange(red.shape[1])[None, :]
    strong = zone & (cols < cx - 0.15 * (xs.max() - xs.min()))
    mild = zone & (cols > cx + 0.15 * (xs.max() - xs.min()))
    red[strong, 1] *= 0.7  # much less green: a* up by ~20
    red[strong, 0] *= 0.8
    red[mild, 1] *= 0.92  # a little: a* up by ~5
    image = np.clip(red, 0, 255).astype(np.uint8)
    regions = infected_regions(image, view.wound_mask, px_per_mm)
    assert len(regions) == 2
    worst, other = regions
    assert worst.grade >= 2 and other.grade == 1
    assert worst.bbox[0] < cx < other.bbox[0] + other.bbox[2]
    for r in regions:
        assert 5.0 < r.reach_mm <= 12.5 and r.area_mm2 > 20
        assert r.peak_delta_a >= r.mean_delta_a


def test_normalisation_steadies_the_grade_across_lighting() -> None:
    """The same red periwound under warm dim light and cool bright light (simulator): its
    redness (a* excess) is closer between the two after normalising on the grey card, and
    on the far skin, than raw; the card comes out at its reference colour."""
    patient = Patient(distance_mm=300.0, wound=Wound(erythema=0.5), card=Card())
    warm = replace(PHOTO, gain=0.5, illuminant_bgr=illuminant(4000.0))
    cool = replace(PHOTO, gain=0.85, illuminant_bgr=illuminant(8000.0))
    px_per_mm = 900.0 / 300.0
    deltas: dict[str, list[float]] = {"raw": [], "far-skin": [], "card": []}
    for exposure in (warm, cool):
        view = capture(patient, exposure=exposure, seed=4, cameras=(0,)).views[0]
        assert view.card_mask is not None and view.card_mask.sum() > 500
        mask = view.wound_mask
        deltas["raw"].append(infection_grade(view.image, mask, px_per_mm).delta_a)
        skin, how = normalise_visit(view.image, mask, px_per_mm)
        assert how.reference == "far-skin"
        deltas["far-skin"].append(infection_grade(skin, mask, px_per_mm).delta_a)
        card, how = normalise_visit(view.image, mask, px_per_mm, view.card_mask)
        assert how.reference == "card"
        assert np.abs(card[view.card_mask].mean(axis=0) - CARD_BGR).max() < 3
        deltas["card"].append(infection_grade(card, mask, px_per_mm).delta_a)
    gap = {k: abs(v[0] - v[1]) for k, v in deltas.items()}
    assert gap["raw"] > 0.3
    assert gap["card"] < gap["raw"] / 3 and gap["far-skin"] < gap["raw"] / 3
    with pytest.raises(ColourError, match="non-empty"):
        normalise(view.image, np.zeros(mask.shape, bool), CARD_BGR)


def test_default_scene_has_no_card() -> None:
    view = capture(Patient(distance_mm=300.0), exposure=PHOTO, seed=4, cameras=(0,)).views[0]
    assert view.card_mask is None
