"""The trained tissue classifier: a small per-pixel network on colour and local texture.

Trained on DFUTissue's labelled diabetic-foot-ulcer crops (``shared.wound.train_tissue``;
its own TrainVal/Test split) for three of our classes: granulation (red), slough (DFUTissue's
fibrin, yellow) and other (callus and other epithelial tissue). DFUTissue has no necrosis
label, so necrosis (black) keeps the colour rule of :mod:`shared.wound.colour`
(L* < 40 and chroma < 15) and overrides the network.

Features per pixel (14): CIELAB at the pixel and Gaussian-smoothed at two scales (2 and 6 %
of the wound's size, at least 1 px), the local standard deviations of L* and a*, chroma
and hue
(as cos/sin). The network: 14 -> 32 -> 32 -> 3, ReLU, softmax; inputs standardised with the
training set's mean and spread. Pure numpy at inference (the weights are ~1,600 numbers of
JSON in ``model/tissue-mlp.json``).
"""

from __future__ import annotations

import json
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.wound import colour

MODEL = Path(__file__).parent / "model" / "tissue-mlp.json"
#: The network's outputs, in order, as :mod:`shared.wound.colour` class numbers.
OUTPUTS = (colour.GRANULATION, colour.SLOUGH, colour.OTHER)
N_FEATURES = 14


def features(image: NDArray[np.uint8], mask: NDArray[np.bool_]) -> NDArray[np.float32]:
    """(N, 14) features of the pixels inside ``mask`` (row-major order)."""
    c = colour.lab(image)
    ys, xs = np.nonzero(mask)
    size = float(max(int(np.ptp(ys)), int(np.ptp(xs)), 1) + 1)
    planes: list[NDArray[np.float32]] = [c]
    for frac in (0.02, 0.06):
        sigma = max(1.0, frac * size)
        weight = cv2.GaussianBlur(mask.astype(np.float32), (0, 0), sigma)
        blurred = cv2.GaussianBlur(c * mask[..., None], (0, 0), sigma)
        planes.append(np.asarray(blurred / np.maximum(weight, 1e-6)[..., None], np.float32))
    sigma = max(1.0, 0.03 * size)
    stds = []
    for ch in (0, 1):  # texture: local spread of L* and of a*
        mean = cv2.GaussianBlur(c[..., ch], (0, 0), sigma)
        sq = cv2.GaussianBlur(c[..., ch] ** 2, (0, 0), sigma)
        stds.append(np.sqrt(np.maximum(sq - mean**2, 0.0)))
    a, b = c[..., 1], c[..., 2]
    chroma = np.hypot(a, b)
    hue = np.arctan2(b, a)
    extra = np.stack([*stds, chroma, np.cos(hue), np.sin(hue)], axis=-1)
    stack = np.concatenate([*planes, extra], axis=-1)
    return np.asarray(stack[mask], np.float32)


class TissueNet:
    """The MLP's weights and its forward pass."""

    def __init__(self, params: dict[str, NDArray[np.float32]]) -> None:
        self.p = params

    @classmethod
    def load(cls, path: Path = MODEL) -> TissueNet:
        raw = json.loads(path.read_text())
        return cls({k: np.asarray(v, np.float32) for k, v in raw["params"].items()})

    def to_json(self) -> dict[str, list[float]]:
        return {k: np.round(v, 6).tolist() for k, v in self.p.items()}

    def logits(self, x: NDArray[np.float32]) -> NDArray[np.float32]:
        p = self.p
        h: NDArray[np.float32] = (x - p["mean"]) / p["scale"]
        h = np.maximum(h @ p["w1"] + p["b1"], 0.0)
        h = np.maximum(h @ p["w2"] + p["b2"], 0.0)
        return np.asarray(h @ p["w3"] + p["b3"], np.float32)


@lru_cache(maxsize=1)
def _net() -> TissueNet:
    return TissueNet.load()


def classify(image: NDArray[np.uint8], mask: NDArray[np.bool_]) -> NDArray[np.int8]:
    """Tissue class of every pixel (-1 outside ``mask``), as :func:`colour.tissue_classes`."""
    rules = colour.tissue_classes(image, mask)  # checks the input too
    out = np.full(mask.shape, -1, np.int8)
    pred = np.argmax(_net().logits(features(image, mask)), axis=1)
    out[mask] = np.asarray(OUTPUTS, np.int8)[pred]
    out[rules == colour.NECROSIS] = colour.NECROSIS
    return out
