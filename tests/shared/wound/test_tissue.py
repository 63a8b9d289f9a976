"""The trained tissue classifier: beats the colour rules on DFUTissue's held-out crops, keeps
the necrosis rule, and its training actually learns."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from shared.wound import colour
from shared.wound.tissue import OUTPUTS, TissueNet, classify, features
from shared.wound.train_tissue import accuracy, load, train

DFUTISSUE = Path(__file__).resolve().parents[4] / "shared" / "data" / "wound" / "dfutissue"


def test_held_out_agreement_beats_the_rules() -> None:
    if not DFUTISSUE.is_dir():
        pytest.skip("DFUTissue (../shared/data/wound/dfutissue) not present")
    test = load(DFUTISSUE, "Test")
    assert len(test) == 16
    got = accuracy(TissueNet.load(), test)
    assert got["network"] >= 0.8  # 0.864 when trained
    assert got["network"] > got["colour_rules"] + 0.1
    assert min(got["recall"].values()) > 0.4


def test_classify_shapes_and_necrosis_rule() -> None:
    rng = np.random.default_rng(1)
    image = np.full((80, 90, 3), (60, 70, 170), np.uint8)  # red granulation-like (BGR)
    image[30:45, 30:45] = (10, 10, 12)  # black eschar
    image += rng.integers(0, 6, image.shape, dtype=np.uint8)
    mask = np.zeros((80, 90), bool)
    mask[10:70, 10:80] = True
    out = classify(image, mask)
    assert out.shape == mask.shape and set(np.unique(out[~mask])) == {-1}
    assert np.all(out[32:43, 32:43] == colour.NECROSIS)
    assert np.mean(out[mask & (out != colour.NECROSIS)] == colour.GRANULATION) > 0.8
    assert features(image, mask).shape == (int(mask.sum()), 14)


def test_training_learns_a_separable_toy_problem() -> None:
    rng = np.random.default_rng(0)
    y = rng.integers(0, len(OUTPUTS), 3000)
    x = rng.normal(0, 1, (3000, 14)).astype(np.float32)
    x[:, 0] += 3 * y  # class in one feature
    net, losses = train(x, y, epochs=5, batch=64)
    assert losses[-1] < 0.5 * losses[0]
    assert np.mean(np.argmax(net.logits(x), axis=1) == y) > 0.85  # Bayes limit ~0.91
