"""Wound segmentation in a photograph: the trained network through OpenCV's DNN module.

The network (``model/wound-seg.onnx``, trained by :mod:`shared.wound.train` on FUSeg) sees
the photograph scaled to 256x256 (RGB, 0..1) and returns per-pixel logits; they are scaled
back to the photograph's size (bilinear) and thresholded at probability 0.5. OpenCV's DNN
module runs it, so neither the robot nor the physician client needs PyTorch.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError

MODEL = Path(__file__).parent / "model" / "wound-seg.onnx"
INPUT_SIZE = 256
#: Mirror images averaged at inference (axes of the NCHW blob): identity, left-right,
#: up-down, both.
TTA_FLIPS: tuple[tuple[int, ...], ...] = ((), (3,), (2,), (2, 3))


class SegmentationError(InputError):
    """An image the segmenter cannot take, or a missing model."""


@functools.lru_cache(maxsize=2)
def _net(path: str) -> Any:
    if not Path(path).is_file():
        raise SegmentationError(f"the segmentation model {path} is missing (retrain: see README)")
    net = cv2.dnn.readNetFromONNX(path)
    net.setPreferableBackend(cv2.dnn.DNN_BACKEND_OPENCV)
    net.setPreferableTarget(cv2.dnn.DNN_TARGET_CPU)
    return net


def wound_probability(
    image: NDArray[np.uint8],
    model: Path = MODEL,
    flips: tuple[tuple[int, ...], ...] = TTA_FLIPS,
) -> NDArray[np.float32]:
    """Per-pixel wound probability, (H, W) float32 in 0..1, of a BGR (H, W, 3) photograph.

    ``flips``: the mirror images whose logits are averaged (axes of the NCHW blob; ``((),)``
    for the network's plain output).
    """
    if (
        not isinstance(image, np.ndarray)
        or image.dtype != np.uint8
        or image.ndim != 3
        or image.shape[2] != 3
    ):
        raise SegmentationError("segmentation needs an 8-bit colour (H, W, 3) BGR image")
    h, w = image.shape[:2]
    if h < 16 or w < 16:
        raise SegmentationError(f"image {w}x{h} is too small to segment (16x16 at least)")
    blob = cv2.dnn.blobFromImage(
        image, 1 / 255.0, (INPUT_SIZE, INPUT_SIZE), swapRB=True, crop=False
    )
    net = _net(str(model))
    logits = np.zeros((INPUT_SIZE, INPUT_SIZE), np.float32)
    for axes in flips:  # test-time augmentation: the mean logit over mirror images
        net.setInput(np.ascontiguousarray(np.flip(blob, axes) if axes else blob))
        out = np.asarray(net.forward(), np.float32)[0, 0]
        logits += np.flip(out, tuple(a - 2 for a in axes)) if axes else out
    logits /= len(flips)
    full = cv2.resize(logits, (w, h), interpolation=cv2.INTER_LINEAR)
    return np.asarray(1.0 / (1.0 + np.exp(-full)), np.float32)


def segment(image: NDArray[np.uint8], model: Path = MODEL) -> NDArray[np.bool_]:
    """The wound mask, (H, W) bool, of a BGR photograph."""
    return np.asarray(wound_probability(image, model) > 0.5)


def refine(
    image: NDArray[np.uint8],
    polygon: list[tuple[float, float]],
    prior: NDArray[np.bool_] | None = None,
    iterations: int = 4,
) -> NDArray[np.bool_]:
    """The wound inside a physician-drawn polygon, snapped to the image's edges (GrabCut).

    Outside the polygon is background for certain; inside is probably wound, and where
    ``prior`` (e.g. :func:`segment`'s mask) says wound, more so. Returns (H, W) bool, never
    outside the polygon.
    """
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise SegmentationError("refinement needs an 8-bit colour (H, W, 3) BGR image")
    if len(polygon) < 3:
        raise SegmentationError("the ROI polygon needs at least 3 vertices")
    h, w = image.shape[:2]
    inside = np.zeros((h, w), np.uint8)
    pts = np.round(np.asarray(polygon, np.float64)).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(inside, [pts], 1)
    if inside.sum() < 16:
        raise SegmentationError("the ROI polygon covers fewer than 16 pixels")
    labels = np.where(inside > 0, cv2.GC_PR_FGD, cv2.GC_BGD).astype(np.uint8)
    if prior is not None:
        if prior.shape != (h, w):
            raise SegmentationError("the prior mask must have the image's size")
        labels[(inside > 0) & ~prior] = cv2.GC_PR_BGD
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    cv2.grabCut(image, labels, None, bgd, fgd, iterations, cv2.GC_INIT_WITH_MASK)  # type: ignore[call-overload]
    wound = (labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)
    return np.asarray(wound & (inside > 0))


def snap(
    image: NDArray[np.uint8],
    roi: NDArray[np.bool_],
    prior: NDArray[np.bool_],
    margin_px: int = 40,
    iterations: int = 4,
) -> NDArray[np.bool_]:
    """The wound inside ``roi``, :func:`segment`'s mask ``prior`` snapped to the image's
    edges (GrabCut on the ROI's bounding box grown by ``margin_px``: outside the ROI
    background for certain, inside probably wound where ``prior`` says so, else probably
    skin).

    The network sees the photograph at 256x256, so its outline of a wound a few dozen
    pixels across falls a pixel or two inside the edge: on the simulated wound 600 mm away
    (~45 px across) it misses 15-40 % of the area, more with red periwound skin. Snapped,
    the 3-D area over 24 laser-off frames of a visit came within -3.0..+3.5 % of the truth
    (healing days 0 and 5 of :func:`shared.sim.scene.healing`; the margin matters: 16 px
    gave -6..+2 %, 40 px the figures above). Where GrabCut finds nothing (or fails)
    ``prior & roi`` is returned. (H, W) bool, never outside ``roi``.
    """
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise SegmentationError("snapping needs an 8-bit colour (H, W, 3) BGR image")
    if roi.shape != image.shape[:2] or prior.shape != roi.shape:
        raise SegmentationError("the ROI and prior masks must have the image's size")
    inside = roi & prior
    ys, xs = np.nonzero(roi)
    if not inside.any() or not (~roi).any():
        return np.asarray(inside)
    h, w = roi.shape
    y0, y1 = max(0, int(ys.min()) - margin_px), min(h, int(ys.max()) + margin_px + 1)
    x0, x1 = max(0, int(xs.min()) - margin_px), min(w, int(xs.max()) + margin_px + 1)
    crop_roi, crop_prior = roi[y0:y1, x0:x1], prior[y0:y1, x0:x1]
    labels = np.full(crop_roi.shape, cv2.GC_BGD, np.uint8)
    labels[crop_roi] = cv2.GC_PR_BGD
    labels[crop_roi & crop_prior] = cv2.GC_PR_FGD
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(np.ascontiguousarray(image[y0:y1, x0:x1]), labels, None, bgd, fgd,  # type: ignore[call-overload]
                    iterations, cv2.GC_INIT_WITH_MASK)  # fmt: skip
    except cv2.error:
        return np.asarray(inside)
    found = ((labels == cv2.GC_FGD) | (labels == cv2.GC_PR_FGD)) & crop_roi
    if not found.any():
        return np.asarray(inside)
    out = np.zeros(roi.shape, bool)
    out[y0:y1, x0:x1] = found
    return out
