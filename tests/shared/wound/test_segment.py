"""Wound segmentation: the shipped network finds the wound in a simulated photograph, the
polygon refinement snaps to it, the CLI writes a mask, bad input is refused."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from shared.codec.masks import polygon_mask
from shared.sim.scene import PHOTO, Patient, capture
from shared.wound.segment import MODEL, SegmentationError, refine, segment, wound_probability
from tests.conftest import run_telemed


def dice(a: np.ndarray, b: np.ndarray) -> float:
    return float(2 * (a & b).sum() / max(a.sum() + b.sum(), 1))


@pytest.fixture(scope="module")
def photo() -> tuple[np.ndarray, np.ndarray]:
    view = capture(Patient(distance_mm=300.0), exposure=PHOTO, seed=2).views[0]
    return view.image, view.wound_mask


def test_model_is_shipped_and_small() -> None:
    assert MODEL.is_file() and MODEL.stat().st_size < 8 * 1024 * 1024


def test_network_finds_the_simulated_wound(photo: tuple[np.ndarray, np.ndarray]) -> None:
    image, truth = photo
    prob = wound_probability(image)
    assert prob.shape == truth.shape and 0 <= prob.min() and prob.max() <= 1
    # Trained on real photographs only, the network is unsure of the synthetic wound, but
    # ranks its pixels above the skin's (ROC AUC) and puts its probability there.
    ranks = np.argsort(np.argsort(prob.ravel())).reshape(prob.shape).astype(np.float64)
    n_pos, n_neg = truth.sum(), (~truth).sum()
    auc = (ranks[truth].sum() - n_pos * (n_pos - 1) / 2) / (n_pos * n_neg)
    assert auc > 0.95
    assert prob[truth].mean() > 100 * prob[~truth].mean()


def test_polygon_refinement_snaps_to_the_wound(photo: tuple[np.ndarray, np.ndarray]) -> None:
    image, truth = photo
    ys, xs = np.nonzero(truth)
    pad = 25
    box = [(xs.min() - pad, ys.min() - pad), (xs.max() + pad, ys.min() - pad),
           (xs.max() + pad, ys.max() + pad), (xs.min() - pad, ys.max() + pad)]  # fmt: skip
    loose = polygon_mask(truth.shape, box)
    refined = refine(image, box)
    assert dice(refined, truth) > 0.8 > dice(loose, truth)
    assert not (refined & ~loose).any()


def test_cli_and_bad_input(tmp_path: Path, photo: tuple[np.ndarray, np.ndarray]) -> None:
    src, out = tmp_path / "photo.png", tmp_path / "mask.png"
    cv2.imwrite(str(src), photo[0])
    proc = run_telemed("wound", "segment", str(src), str(out))
    assert proc.returncode == 0, proc.stderr
    mask = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    assert set(np.unique(mask)) <= {0, 255}
    assert json.loads(proc.stdout)["wound_pixels"] == int((mask > 0).sum())
    bad = run_telemed("wound", "segment", str(tmp_path / "none.png"), str(out))
    assert bad.returncode == 1 and "cannot read image" in bad.stderr
    with pytest.raises(SegmentationError, match="colour"):
        segment(np.zeros((64, 64), np.uint8))
    with pytest.raises(SegmentationError, match="too small"):
        segment(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(SegmentationError, match="3 vertices"):
        refine(photo[0], [(1, 1), (5, 5)])


FUSEG = Path(__file__).resolve().parents[4] / "shared" / "data" / "wound" / "fuseg-train"


def test_real_photographs_held_out_from_training() -> None:
    """FUSeg photographs the network was neither trained nor chosen on (every 6th of
    ``split.json``'s test list: 14 images): pooled Dice >= 0.7, far above the redness threshold
    the bench keeps as its classical anchor."""
    if not FUSEG.is_dir():
        pytest.skip("FUSeg (../shared/data/wound/fuseg-train) not present")
    split = json.loads((MODEL.parent / "split.json").read_text())
    names = split["test"][::6]
    assert len(names) == 14 and not set(names) & (set(split["train"]) | set(split["validation"]))
    ours, anchor = np.zeros(3), np.zeros(3)  # tp, fp, fn over every pixel of the set
    for name in names:
        image = cv2.imread(str(FUSEG / "images" / f"{name}.jpg"), cv2.IMREAD_COLOR)
        truth = cv2.imread(str(FUSEG / "labels" / f"{name}.png"), cv2.IMREAD_GRAYSCALE) > 0
        a = cv2.cvtColor(image, cv2.COLOR_BGR2LAB)[..., 1]
        redness = cv2.threshold(a, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)[1] > 0
        for total, mask in ((ours, segment(image)), (anchor, redness)):
            total += ((mask & truth).sum(), (mask & ~truth).sum(), (~mask & truth).sum())
    pooled = {
        k: 2 * t[0] / (2 * t[0] + t[1] + t[2]) for k, t in (("ours", ours), ("redness", anchor))
    }
    assert pooled["ours"] >= 0.7, pooled
    assert pooled["ours"] > pooled["redness"] + 0.3, pooled
