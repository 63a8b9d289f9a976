"""Train the tissue classifier on DFUTissue (numpy only, one CPU core, about a minute).

``python -m shared.wound.train_tissue [DATA_DIR]`` (default ``../shared/data/wound/dfutissue``)
trains on the ``TrainVal`` crops, evaluates on ``Test`` (pixel accuracy over labelled pixels,
beside the colour rules'), and writes ``model/tissue-mlp.json`` with the log.
Labels: 1 fibrin -> slough, 2 granulation -> granulation, 3 callus -> other.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from shared.wound import colour
from shared.wound.tissue import MODEL, N_FEATURES, OUTPUTS, TissueNet, features

#: DFUTissue label -> index into OUTPUTS (granulation, slough, other).
LABEL_TO_OUTPUT = {1: 1, 2: 0, 3: 2}
SEED = 2026


def load(root: Path, split: str) -> list[tuple[np.ndarray, np.ndarray]]:
    out = []
    for ann in sorted((root / "Original" / "Annotations" / split).glob("*.png")):
        image = cv2.imread(str(ann).replace("Annotations", "Images"), cv2.IMREAD_COLOR)
        labels = cv2.imread(str(ann), cv2.IMREAD_UNCHANGED)
        if image is None or labels is None or labels.shape != image.shape[:2] or not labels.any():
            continue
        out.append((np.asarray(image, np.uint8), np.asarray(labels, np.uint8)))
    return out


def dataset(items: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    xs, ys = [], []
    for image, labels in items:
        mask = labels > 0
        xs.append(features(image, mask))
        ys.append(np.vectorize(LABEL_TO_OUTPUT.get)(labels[mask]))
    return np.concatenate(xs), np.concatenate(ys).astype(np.int64)


def _init(rng: np.random.Generator, x: np.ndarray) -> dict[str, np.ndarray]:
    def layer(n_in: int, n_out: int) -> tuple[np.ndarray, np.ndarray]:
        return rng.normal(0, np.sqrt(2 / n_in), (n_in, n_out)).astype(np.float32), np.zeros(
            n_out, np.float32
        )

    w1, b1 = layer(N_FEATURES, 32)
    w2, b2 = layer(32, 32)
    w3, b3 = layer(32, len(OUTPUTS))
    return {
        "mean": x.mean(axis=0).astype(np.float32),
        "scale": (x.std(axis=0) + 1e-6).astype(np.float32),
        "w1": w1, "b1": b1, "w2": w2, "b2": b2, "w3": w3, "b3": b3,
    }  # fmt: skip


def train(
    x: np.ndarray, y: np.ndarray, epochs: int = 12, batch: int = 512, lr: float = 3e-3
) -> tuple[TissueNet, list[float]]:
    """Adam on class-balanced cross-entropy."""
    rng = np.random.default_rng(SEED)
    p = _init(rng, x)
    trainable = ["w1", "b1", "w2", "b2", "w3", "b3"]
    m = {k: np.zeros_like(p[k]) for k in trainable}
    v = {k: np.zeros_like(p[k]) for k in trainable}
    counts = np.bincount(y, minlength=len(OUTPUTS)).astype(np.float64)
    class_w = (counts.sum() / (len(OUTPUTS) * np.maximum(counts, 1))).astype(np.float32)
    xs = ((x - p["mean"]) / p["scale"]).astype(np.float32)
    step, losses = 0, []
    for _ in range(epochs):
        order = rng.permutation(len(xs))
        total = 0.0
        for start in range(0, len(xs), batch):
            idx = order[start : start + batch]
            h0, t = xs[idx], y[idx]
            z1 = h0 @ p["w1"] + p["b1"]
            h1 = np.maximum(z1, 0)
            z2 = h1 @ p["w2"] + p["b2"]
            h2 = np.maximum(z2, 0)
            z3 = h2 @ p["w3"] + p["b3"]
            z3 -= z3.max(axis=1, keepdims=True)
            prob = np.exp(z3)
            prob /= prob.sum(axis=1, keepdims=True)
            w = class_w[t]
            total += float(-(w * np.log(prob[np.arange(len(t)), t] + 1e-9)).sum())
            g3 = prob
            g3[np.arange(len(t)), t] -= 1
            g3 *= (w / w.sum())[:, None]
            grads = {"w3": h2.T @ g3, "b3": g3.sum(axis=0)}
            g2 = (g3 @ p["w3"].T) * (z2 > 0)
            grads["w2"], grads["b2"] = h1.T @ g2, g2.sum(axis=0)
            g1 = (g2 @ p["w2"].T) * (z1 > 0)
            grads["w1"], grads["b1"] = h0.T @ g1, g1.sum(axis=0)
            step += 1
            for k in trainable:
                m[k] = 0.9 * m[k] + 0.1 * grads[k]
                v[k] = 0.999 * v[k] + 0.001 * grads[k] ** 2
                mh, vh = m[k] / (1 - 0.9**step), v[k] / (1 - 0.999**step)
                p[k] -= (lr * mh / (np.sqrt(vh) + 1e-8)).astype(np.float32)
        losses.append(total / w_sum(class_w, y))
    return TissueNet(p), losses


def w_sum(class_w: np.ndarray, y: np.ndarray) -> float:
    return float(class_w[y].sum())


def accuracy(net: TissueNet, items: list[tuple[np.ndarray, np.ndarray]]) -> dict[str, Any]:
    """Pixel agreement with the labels: the network, and the colour rules, same pixels."""
    hit_net = hit_rules = total = 0
    per = np.zeros((3, 2))
    rules_out = {colour.GRANULATION: 0, colour.SLOUGH: 1, colour.OTHER: 2}
    for image, labels in items:
        mask = labels > 0
        truth = np.vectorize(LABEL_TO_OUTPUT.get)(labels[mask])
        pred = np.argmax(net.logits(features(image, mask)), axis=1)
        rules = colour.tissue_classes(image, mask)[mask]
        rules_idx = np.vectorize(lambda r: rules_out.get(int(r), -1))(rules)
        hit_net += int((pred == truth).sum())
        hit_rules += int((rules_idx == truth).sum())
        total += len(truth)
        for k in range(3):
            sel = truth == k
            per[k] += (int((pred[sel] == k).sum()), int(sel.sum()))
    return {
        "network": round(hit_net / total, 4),
        "colour_rules": round(hit_rules / total, 4),
        "pixels": total,
        "recall": {
            name: round(per[k, 0] / max(per[k, 1], 1), 4)
            for k, name in enumerate(("granulation", "slough", "other"))
        },
    }


def main(root: Path) -> None:
    t0 = time.time()
    train_items, test_items = load(root, "TrainVal"), load(root, "Test")
    x, y = dataset(train_items)
    net, losses = train(x, y)
    log = {
        "data": "DFUTissue Original, TrainVal (train) / Test (evaluation)",
        "train_images": len(train_items),
        "test_images": len(test_items),
        "train_pixels": int(len(y)),
        "epochs": len(losses),
        "loss": [round(v, 4) for v in losses],
        "test": accuracy(net, test_items),
        "train": accuracy(net, train_items),
        "seconds": round(time.time() - t0, 1),
    }
    MODEL.write_text(json.dumps({"params": net.to_json(), "log": log}) + "\n")
    print(json.dumps(log, indent=1))


if __name__ == "__main__":
    default = Path(__file__).resolve().parents[3] / "shared" / "data" / "wound" / "dfutissue"
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else default)
