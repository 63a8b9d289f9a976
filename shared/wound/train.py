"""Train the wound segmentation network (needs the ``[train]`` extra: PyTorch, CPU is fine).

``python -m shared.wound.train --data ../shared/data/wound/fuseg-train --out shared/wound/model``

A small U-Net (4 levels, 16-128 channels, ~0.5 M parameters) on 256x256 inputs, trained on
80 % of FUSeg's 810 labelled photographs with binary cross-entropy + soft Dice, flips,
quarter turns and colour jitter; AdamW with a one-cycle schedule.

The split is three-way and seeded (``split.json``): ``train`` (80 %), ``validation`` (10 %)
for every choice (the epoch exported, whether mirror images are averaged at inference) and
``test`` (10 %), which this script never reads: ``telemed bench wound`` reports it. The best
epoch on the validation images (mean Dice at threshold 0.5, 256x256) is exported to ONNX
(``wound-seg.onnx``), which the runtime reads through OpenCV's DNN module, so nothing else
needs PyTorch; the exported model's validation Dice at full size, with and without the mirror
averaging, closes ``train-log.json``, which records every epoch.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import cv2
import numpy as np

SIZE = 256


def load_split(data: Path, seed: int, held_out: float) -> dict[str, list[str]]:
    """``train`` / ``validation`` / ``test`` names: ``held_out`` of the images, seeded, halved
    between validation and test (the training set is the one earlier models were trained on)."""
    names = sorted(p.stem for p in (data / "images").glob("*.jpg"))
    order = np.random.default_rng(seed).permutation(len(names))
    n_held = round(held_out * len(names))
    n_val = n_held // 2
    return {
        "train": sorted(names[i] for i in order[n_held:]),
        "validation": sorted(names[i] for i in order[:n_val]),
        "test": sorted(names[i] for i in order[n_val:n_held]),
    }


def load(data: Path, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    xs = np.empty((len(names), SIZE, SIZE, 3), np.uint8)
    ys = np.empty((len(names), SIZE, SIZE), np.uint8)
    for i, name in enumerate(names):
        image = cv2.imread(str(data / "images" / f"{name}.jpg"), cv2.IMREAD_COLOR)
        label = cv2.imread(str(data / "labels" / f"{name}.png"), cv2.IMREAD_GRAYSCALE)
        xs[i] = cv2.resize(image, (SIZE, SIZE), interpolation=cv2.INTER_AREA)
        ys[i] = cv2.resize(label, (SIZE, SIZE), interpolation=cv2.INTER_AREA) > 127
    return xs, ys


def build_model():  # type: ignore[no-untyped-def]
    import torch
    from torch import nn

    def block(cin: int, cout: int) -> nn.Sequential:
        return nn.Sequential(
            nn.Conv2d(cin, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
            nn.Conv2d(cout, cout, 3, padding=1, bias=False),
            nn.BatchNorm2d(cout),
            nn.ReLU(inplace=True),
        )

    class UNet(nn.Module):
        def __init__(self, widths: tuple[int, ...] = (8, 16, 32, 64, 128)) -> None:
            super().__init__()
            self.down = nn.ModuleList()
            cin = 3
            for w in widths:
                self.down.append(block(cin, w))
                cin = w
            self.up = nn.ModuleList()
            self.merge = nn.ModuleList()
            for w in reversed(widths[:-1]):
                self.up.append(nn.ConvTranspose2d(cin, w, 2, stride=2))
                self.merge.append(block(2 * w, w))
                cin = w
            self.head = nn.Conv2d(cin, 1, 1)
            self.pool = nn.MaxPool2d(2)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            skips = []
            for i, layer in enumerate(self.down):
                x = layer(x if i == 0 else self.pool(x))
                skips.append(x)
            skips.pop()
            for up, merge in zip(self.up, self.merge, strict=True):
                x = merge(torch.cat([up(x), skips.pop()], dim=1))
            return self.head(x)

    return UNet()


def to_tensor(xs: np.ndarray):  # type: ignore[no-untyped-def]
    """BGR uint8 (N, H, W, 3) -> float (N, 3, H, W) in 0..1, RGB order."""
    import torch

    return torch.from_numpy(xs[..., ::-1].copy()).permute(0, 3, 1, 2).float() / 255.0


def augment(
    x: np.ndarray, y: np.ndarray, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    if rng.random() < 0.5:
        x, y = x[:, ::-1], y[:, ::-1]
    if rng.random() < 0.5:
        x, y = x[::-1], y[::-1]
    k = int(rng.integers(4))
    x, y = np.rot90(x, k), np.rot90(y, k)
    gain = rng.uniform(0.85, 1.15, 3)
    bias = rng.uniform(-12, 12)
    x = np.clip(x.astype(np.float32) * gain + bias, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(x), np.ascontiguousarray(y)


def dice_scores(prob: np.ndarray, truth: np.ndarray) -> np.ndarray:
    pred = prob > 0.5
    inter = (pred & truth).sum(axis=(1, 2))
    total = pred.sum(axis=(1, 2)) + truth.sum(axis=(1, 2))
    return np.where(total > 0, 2 * inter / np.maximum(total, 1), 1.0)


def main() -> None:
    import torch

    ap = argparse.ArgumentParser()
    ap.add_argument("--data", type=Path, default=Path("../shared/data/wound/fuseg-train"))
    ap.add_argument("--out", type=Path, default=Path(__file__).parent / "model")
    ap.add_argument("--epochs", type=int, default=30)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--lr", type=float, default=3e-3)
    ap.add_argument("--seed", type=int, default=2026)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(args.seed)
    split = load_split(args.data, args.seed, 0.2)
    train_names, val_names = split["train"], split["validation"]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "split.json").write_text(json.dumps({"seed": args.seed, **split}, indent=1))
    xtr, ytr = load(args.data, train_names)
    xva, yva = load(args.data, val_names)
    model = build_model()
    opt = torch.optim.AdamW(model.parameters(), lr=args.lr, weight_decay=1e-4)
    steps = args.epochs * (len(train_names) // args.batch)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=args.lr, total_steps=steps)
    bce = torch.nn.BCEWithLogitsLoss()
    log = []
    best = -1.0
    for epoch in range(args.epochs):
        start = time.time()
        model.train()
        order = rng.permutation(len(train_names))
        losses = []
        for b in range(len(order) // args.batch):
            idx = order[b * args.batch : (b + 1) * args.batch]
            pairs = [augment(xtr[i], ytr[i], rng) for i in idx]
            x = to_tensor(np.stack([p[0] for p in pairs]))
            y = torch.from_numpy(np.stack([p[1] for p in pairs])[:, None].astype(np.float32))
            logits = model(x)
            prob = torch.sigmoid(logits)
            inter = (prob * y).sum(dim=(1, 2, 3))
            soft_dice = 1 - (2 * inter + 1) / (prob.sum(dim=(1, 2, 3)) + y.sum(dim=(1, 2, 3)) + 1)
            loss = bce(logits, y) + soft_dice.mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            losses.append(float(loss))
        model.eval()
        with torch.no_grad():
            probs = np.concatenate(
                [
                    torch.sigmoid(model(to_tensor(xva[i : i + 16]))).numpy()[:, 0]
                    for i in range(0, len(xva), 16)
                ]
            )
        dice = float(dice_scores(probs, yva.astype(bool)).mean())
        entry = {
            "epoch": epoch + 1,
            "loss": float(np.mean(losses)),
            "validation_dice_256": dice,
            "seconds": time.time() - start,
        }
        log.append(entry)
        print(json.dumps(entry), flush=True)
        if dice > best:
            best = dice
            torch.save(model.state_dict(), args.out / "best.pt")
        (args.out / "train-log.json").write_text(json.dumps(log, indent=1))
    model.load_state_dict(torch.load(args.out / "best.pt"))
    model.eval()
    torch.onnx.export(
        model, torch.zeros(1, 3, SIZE, SIZE), str(args.out / "wound-seg.onnx"),
        input_names=["image"], output_names=["logits"], opset_version=17, dynamo=False,
    )  # fmt: skip
    (args.out / "best.pt").unlink()
    log.append(choose_mirror_averaging(args.data, val_names, args.out / "wound-seg.onnx"))
    log[-1]["best_validation_dice_256"] = best
    (args.out / "train-log.json").write_text(json.dumps(log, indent=1))
    print(json.dumps(log[-1]))


def choose_mirror_averaging(data: Path, names: list[str], model: Path) -> dict[str, object]:
    """The exported model's validation Dice at full size (pooled over pixels and mean over
    images), with the mirror averaging the runtime does and without: the evidence for
    :data:`shared.wound.segment.TTA_FLIPS`."""
    from shared.wound.segment import TTA_FLIPS, wound_probability

    result: dict[str, object] = {"choice": "mirror averaging", "images": len(names)}
    for label, flips in (("mirrors", TTA_FLIPS), ("plain", ((),))):
        pooled = np.zeros(3)
        per_image = []
        for name in names:
            image = cv2.imread(str(data / "images" / f"{name}.jpg"), cv2.IMREAD_COLOR)
            truth = cv2.imread(str(data / "labels" / f"{name}.png"), cv2.IMREAD_GRAYSCALE) > 0
            pred = wound_probability(np.asarray(image, np.uint8), model, flips) > 0.5
            tp, fp, fn = (pred & truth).sum(), (pred & ~truth).sum(), (~pred & truth).sum()
            pooled += (tp, fp, fn)
            per_image.append(2 * tp / (2 * tp + fp + fn) if tp + fp + fn else 1.0)
        result[label] = {
            "pooled_dice": round(float(2 * pooled[0] / (2 * pooled[0] + pooled[1] + pooled[2])), 4),
            "mean_dice": round(float(np.mean(per_image)), 4),
        }
    return result


if __name__ == "__main__":
    main()
