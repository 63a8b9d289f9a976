"""Benchmark ``wound``: segmentation on FUSeg's test images (the ``test`` third of the split in
``shared/wound/model/split.json``: never trained on, never used for a choice; the epoch and
the mirror averaging were chosen on ``validation``) and on medetec-224: Dice pooled over
every pixel (FUSeg's way), and mean Dice, IoU, precision, recall (per image, then averaged;
an image with neither a true nor a predicted wound scores 1), and inference ms per 512x512
image on one core (OpenCV DNN, one thread).

The classical anchor: a colour threshold (CIELAB a* above Otsu's threshold), which
CLARIFICATIONS/the issue put at Dice ~0.05 on whole FUSeg images.

Area: the simulated rig (``shared/sim/scene.py``) photographs the patient in random poses,
planar (tilts up to 25 degrees) and a limb (radius 45 mm, axis turned up to 25 degrees), at
350-500 mm; the distance comes from the laser (``measure`` on the measurement exposure), the
wound mask is the true one (segmentation is scored above), and the 3-D area
(:func:`shared.wound.area.measure_wound`) and the naive projected area are compared with the
true skin area: median and p95 of the absolute relative error.
"""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from shared.wound.segment import MODEL, segment


def scores(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    tp = float((pred & truth).sum())
    fp = float((pred & ~truth).sum())
    fn = float((~pred & truth).sum())
    if tp + fp + fn == 0:
        return {"dice": 1.0, "iou": 1.0, "precision": 1.0, "recall": 1.0}
    return {
        "dice": 2 * tp / (2 * tp + fp + fn),
        "iou": tp / (tp + fp + fn),
        "precision": tp / (tp + fp) if tp + fp else 0.0,
        "recall": tp / (tp + fn) if tp + fn else 1.0,
    }


def redness_threshold(image: np.ndarray) -> np.ndarray:
    """The classical anchor: CIELAB a* (redness) above Otsu's threshold."""
    a = cv2.cvtColor(image, cv2.COLOR_BGR2LAB)[..., 1]
    _, mask = cv2.threshold(a, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return mask > 0


def evaluate(pairs: list[tuple[Path, Path]]) -> dict[str, Any]:
    ours, anchor, times = [], [], []
    pooled = {"ours": np.zeros(3), "redness-otsu": np.zeros(3)}  # tp, fp, fn over all pixels
    for image_path, label_path in pairs:
        image = np.asarray(cv2.imread(str(image_path), cv2.IMREAD_COLOR), np.uint8)
        label = np.asarray(cv2.imread(str(label_path), cv2.IMREAD_GRAYSCALE))
        truth = np.asarray(label > 0)  # FUSeg 0/255, Medetec 0/1
        start = time.perf_counter()
        pred = segment(image)
        times.append(
            (time.perf_counter() - start) * 1e3 * (512 * 512) / (image.shape[0] * image.shape[1])
        )
        ours.append(scores(pred, truth))
        other = redness_threshold(image)
        anchor.append(scores(other, truth))
        for name, mask in (("ours", pred), ("redness-otsu", other)):
            pooled[name] += ((mask & truth).sum(), (mask & ~truth).sum(), (~mask & truth).sum())

    def mean(rows: list[dict[str, float]]) -> dict[str, float]:
        return {k: round(float(np.mean([r[k] for r in rows])), 4) for k in rows[0]}

    def dice(tp_fp_fn: np.ndarray) -> float:
        tp, fp, fn = tp_fp_fn
        return round(float(2 * tp / max(2 * tp + fp + fn, 1)), 4)

    return {
        "images": len(pairs),
        # FUSeg's definition (CLARIFICATIONS): Dice pooled over every pixel of the set
        "pooled_dice": {name: dice(v) for name, v in pooled.items()},
        # and the mean over images (lower: many wounds are tiny)
        "ours": mean(ours),
        "redness-otsu": mean(anchor),
        "ms_per_512px_image": round(float(np.median(times)), 1),
    }


def area_poses(count: int, seed: int) -> dict[str, Any]:
    from shared.sim.cross import CrossRig
    from shared.sim.scene import PHOTO, Patient, Wound, capture
    from shared.vision.rig import Rig, measure
    from shared.wound.area import measure_wound

    sim = CrossRig()
    rig = Rig.from_json(sim.rig_json())
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {}
    for shape in ("plane", "cylinder"):
        ours, naive = [], []
        for k in range(count):
            tilt = (
                float(rng.uniform(-25, 25)),
                float(rng.uniform(-25, 25)) if shape == "plane" else 0.0,
            )
            wound = Wound(
                radius_mm=float(rng.uniform(9, 16)), phases=tuple(rng.uniform(0, 6.28, 3)), seed=k
            )
            patient = Patient(
                shape=shape, distance_mm=float(rng.uniform(350, 500)), tilt_deg=tilt, wound=wound
            )
            distance = measure(
                rig, [v.image for v in capture(patient, sim, seed=k).views]
            ).distance_mm
            photo = capture(patient, sim, exposure=PHOTO, seed=1000 + k)
            geometry = measure_wound(
                rig, [v.image for v in photo.views], photo.views[0].wound_mask, distance
            )
            ours.append(abs(geometry.area_mm2 / photo.area_mm2 - 1))
            naive.append(abs(geometry.projected_area_mm2 / photo.area_mm2 - 1))
        out[shape] = {
            "poses": count,
            "ours_median_pct": round(100 * float(np.median(ours)), 2),
            "ours_p95_pct": round(100 * float(np.percentile(ours, 95)), 2),
            "projected_median_pct": round(100 * float(np.median(naive)), 2),
            "projected_p95_pct": round(100 * float(np.percentile(naive, 95)), 2),
        }
    return out


def healing_series(trials: int, seed: int) -> dict[str, Any]:
    """Predicted healing day after 2, 3, 4 and 6 weekly visits on series of known decay
    (k ~ U(0.02, 0.08) per day, A0 ~ U(200, 1500) mm^2, 8 % log-normal measurement noise):
    median and p90 absolute error (days) and the 90 % interval's coverage."""
    from shared.wound.progress import HEALED_MM2, progress

    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {}
    for visits in (2, 3, 4, 6):
        errors, covered, counted = [], 0, 0
        for _ in range(trials):
            k, a0 = rng.uniform(0.02, 0.08), rng.uniform(200, 1500)
            days = 7.0 * np.arange(visits)
            areas = a0 * np.exp(-k * days) * np.exp(rng.normal(0, 0.08, visits))
            p = progress(days.tolist(), areas.tolist(), confidence=0.9)
            truth = np.log(a0 / HEALED_MM2) / k
            errors.append(abs(p.healing_day - truth) if p.healing_day is not None else np.inf)
            if p.healing_interval_days is not None:
                counted += 1
                covered += p.healing_interval_days[0] <= truth <= p.healing_interval_days[1]
        out[str(visits)] = {
            "median_abs_error_days": round(float(np.median(errors)), 1),
            "p90_abs_error_days": round(float(np.percentile(errors, 90)), 1),
            "interval_coverage_90": round(covered / counted, 3) if counted else None,
        }
    return out


#: The grid of infected regions: areas (mm^2) x heights (mm, raised and sunken).
VOLUME_AREAS = (20.0, 60.0, 200.0)
VOLUME_HEIGHTS = (0.5, 1.5, 3.0)
#: Draws of each scene, the skin's texture (``Patient.seed = r``) and the sensor noise new
#: in each: a median over one draw's 18 regions per surface is itself noisy.
VOLUME_REPEATS = 3


def infected_volume(seed: int, repeats: int = VOLUME_REPEATS) -> dict[str, Any]:
    """Infected regions in 3-D (:mod:`shared.wound.volume`) on the simulated rig: every
    area of :data:`VOLUME_AREAS` at every height of :data:`VOLUME_HEIGHTS`, raised and
    sunken, and a flat red patch of each area, three regions per scene around the wound
    (periwound, 2 mm outside its edge), on a tilted plane and on the limb (radius 45 mm),
    400 mm away, photograph exposure (sensor noise 1.5 levels); the search is centred on the
    true laser distance; each scene drawn ``repeats`` times (skin texture seed ``r``, capture
    seeds ``seed + 1000 r + k``; ``r = 0`` is the run before repeats were added). Per
    surface: median and p90 of the absolute relative volume error and 3-D area error, the
    volume median of each draw, and the flat patches' mean |elevation| (mm)."""
    from shared.sim.cross import CrossRig
    from shared.sim.scene import PHOTO, Patient, Wound, beside, capture
    from shared.vision.rig import Rig
    from shared.wound.area import AreaError
    from shared.wound.volume import measure_regions

    sim = CrossRig()
    rig = Rig.from_json(sim.rig_json())
    specs = [(a, h) for a in VOLUME_AREAS for v in VOLUME_HEIGHTS for h in (v, -v)]
    specs += [(a, 0.0) for a in VOLUME_AREAS]
    out: dict[str, Any] = {}
    for shape in ("plane", "cylinder"):
        wound = Wound() if shape == "plane" else Wound(centre=(6.0, 12.0), radius_mm=10.0)
        tilt = (10.0, -8.0) if shape == "plane" else (12.0, 0.0)
        vol_err, area_err, flat, rows, failed, start = [], [], [], [], 0, time.perf_counter()
        per_capture: list[list[float]] = [[] for _ in range(repeats)]
        for r, k in ((r, k) for r in range(repeats) for k in range(0, len(specs), 3)):
            group = specs[k : k + 3]
            angles = (0.0, 2.1, -2.1)
            regions = tuple(beside(wound, t, a, h) for t, (a, h) in zip(angles, group, strict=True))
            patient = Patient(shape=shape, distance_mm=400.0, tilt_deg=tilt, wound=wound,
                              regions=regions, seed=r)  # fmt: skip
            shot = capture(patient, sim, exposure=PHOTO, seed=seed + 1000 * r + k)
            view = shot.views[0]
            try:
                found = measure_regions(
                    rig, [v.image for v in shot.views], view.wound_mask, shot.distance_mm
                )
            except AreaError:
                failed += len(group)
                continue
            labels = view.region_labels
            assert labels is not None
            seen = set()
            for region in found:
                x, y, bw, bh = region.colour.bbox
                ids, counts = np.unique(labels[y : y + bh, x : x + bw], return_counts=True)
                if not (ids > 0).any():
                    continue
                j = int(ids[ids > 0][np.argmax(counts[ids > 0])]) - 1
                if j in seen:
                    continue
                seen.add(j)
                truth = shot.regions[j]
                a_err = abs(region.area_3d_mm2 / float(truth["area_mm2"]) - 1)
                area_err.append(a_err)
                row = {"area_mm2": truth["area_mm2"], "height_mm": truth["height_mm"],
                       "area_3d_mm2": round(region.area_3d_mm2, 2),
                       "volume_mm3": round(region.volume_mm3, 2),
                       "true_volume_mm3": round(float(truth["volume_mm3"]), 2),
                       "kind": region.kind, "capture": r}  # fmt: skip
                if truth["kind"] == "flat":
                    flat.append(abs(region.mean_elevation_mm))
                else:
                    vol_err.append(abs(region.volume_mm3 / float(truth["volume_mm3"]) - 1))
                    per_capture[r].append(vol_err[-1])
                rows.append(row)
            failed += len(group) - len(seen)
        out[shape] = {
            "regions": len(rows),
            "failed": failed,
            "volume_median_pct": round(100 * float(np.median(vol_err)), 1),
            "volume_p90_pct": round(100 * float(np.percentile(vol_err, 90)), 1),
            "volume_median_pct_per_capture": [
                round(100 * float(np.median(e)), 1) if e else None for e in per_capture
            ],
            "area_3d_median_pct": round(100 * float(np.median(area_err)), 2),
            "area_3d_p90_pct": round(100 * float(np.percentile(area_err, 90)), 2),
            "flat_mean_abs_elevation_mm": round(float(np.mean(flat)), 3) if flat else None,
            "seconds_per_scene": round(
                (time.perf_counter() - start) / (repeats * len(specs) / 3), 1
            ),
            "per_region": rows,
        }
    return out


#: The lightings of :func:`colour_steadiness`: colour temperatures (K) x exposure gains.
LIGHT_KELVIN = (4000.0, 5000.0, 6500.0, 8000.0)
LIGHT_GAINS = (0.5, 0.65, 0.85)
#: Periwound erythema strengths of :func:`colour_steadiness` (grades ~1 to ~3).
LIGHT_ERYTHEMA = (0.4, 0.9, 1.4)


def colour_steadiness(seed: int) -> dict[str, Any]:
    """The visit's colour reference (:func:`shared.wound.colour.normalise_visit`): one
    patient (plane, 350 mm, a grey card beside the wound) at each periwound erythema of
    :data:`LIGHT_ERYTHEMA` photographed under every colour temperature x exposure of
    :data:`LIGHT_KELVIN` x :data:`LIGHT_GAINS` (reference view, sensor noise 1.5 levels);
    the redness (excess a*) and its grade raw, normalised on the far skin and on the card.
    Per erythema and method: the excess a*'s spread (max - min, and standard deviation)
    across the lightings and how many lightings give the grade under the reference light
    (white, gain 0.85); pooled: the mean spread and the share of such grades."""
    from dataclasses import replace

    from shared.sim.scene import PHOTO, Card, Patient, Wound, capture, illuminant
    from shared.wound.colour import infection_grade, normalise_visit

    methods = ("raw", "far-skin", "card")
    px_per_mm = 900.0 / 350.0
    rows: dict[str, Any] = {}
    pooled: dict[str, dict[str, list[float]]] = {m: {"spread": [], "same": []} for m in methods}
    start = time.perf_counter()
    for e, strength in enumerate(LIGHT_ERYTHEMA):
        patient = Patient(distance_mm=350.0, wound=Wound(erythema=strength), card=Card())
        reference: dict[str, int] = {}
        got: dict[str, list[tuple[float, int]]] = {m: [] for m in methods}
        lights = [(k, g) for k in LIGHT_KELVIN for g in LIGHT_GAINS]
        lights.sort(key=lambda kg: (kg != (6500.0, 0.85), kg))  # the reference light first
        for n, (kelvin, gain) in enumerate(lights):
            exposure = replace(PHOTO, gain=gain, illuminant_bgr=illuminant(kelvin))
            view = capture(patient, exposure=exposure, seed=seed + 100 * e + n, cameras=(0,))
            photo, mask = view.views[0].image, view.views[0].wound_mask
            images = {
                "raw": photo,
                "far-skin": normalise_visit(photo, mask, px_per_mm)[0],
                "card": normalise_visit(photo, mask, px_per_mm, view.views[0].card_mask)[0],
            }
            for m, image in images.items():
                r = infection_grade(image, mask, px_per_mm)
                got[m].append((r.delta_a, r.grade))
                if n == 0:
                    reference[m] = r.grade
        rows[str(strength)] = {}
        for m in methods:
            deltas = np.array([d for d, _ in got[m]])
            same = float(np.mean([g == reference["raw"] for _, g in got[m]]))
            rows[str(strength)][m] = {
                "delta_a_min": round(float(deltas.min()), 2),
                "delta_a_max": round(float(deltas.max()), 2),
                "delta_a_spread": round(float(np.ptp(deltas)), 2),
                "delta_a_std": round(float(deltas.std()), 3),
                "grades": sorted({int(g) for _, g in got[m]}),
                "grade_as_reference_light": round(same, 3),
            }
            pooled[m]["spread"].append(float(np.ptp(deltas)))
            pooled[m]["same"].append(same)
    return {
        "lightings": {"kelvin": list(LIGHT_KELVIN), "gains": list(LIGHT_GAINS)},
        "per_erythema": rows,
        "pooled": {
            m: {
                "mean_delta_a_spread": round(float(np.mean(pooled[m]["spread"])), 2),
                "grade_as_reference_light": round(float(np.mean(pooled[m]["same"])), 3),
            }
            for m in methods
        },
        "seconds": round(time.perf_counter() - start, 1),
    }


def colour_table(result: dict[str, Any]) -> str:
    """The colour-reference rows: the redness's spread across lightings per method."""
    lines = [
        "| erythema | method | excess a* min - max (spread) | grades seen | grade as under "
        "the reference light |",
        "|---:|---|---:|---:|---:|",
    ]
    for strength, per in result["per_erythema"].items():
        for m, r in per.items():
            grades = ", ".join(str(g) for g in r["grades"])
            lines.append(
                f"| {strength} | {m} | {r['delta_a_min']:.2f} - {r['delta_a_max']:.2f} "
                f"({r['delta_a_spread']:.2f}) | {grades} | "
                f"{100 * r['grade_as_reference_light']:.0f} % |"
            )
    return "\n".join(lines)


DFU_CLASSES = {1: "fibrin", 2: "granulation", 3: "callus"}
#: Our colour classes for DFUTissue's labels: fibrin is the yellow slough, callus is neither.
DFU_TO_OURS = {1: "slough", 2: "granulation", 3: "other"}


def tissue_agreement(root: Path) -> dict[str, Any]:
    """Our colour tissue classes against DFUTissue's per-pixel labels (fibrin, granulation,
    callus) on all its labelled pixels: per-label share of each of our classes."""
    from shared.wound.colour import GRANULATION, NECROSIS, OTHER, SLOUGH, tissue_classes

    names = {GRANULATION: "granulation", SLOUGH: "slough", NECROSIS: "necrosis", OTHER: "other"}
    confusion = {label: dict.fromkeys(names.values(), 0) for label in DFU_CLASSES.values()}
    images = 0
    for ann in sorted((root / "Original" / "Annotations").glob("*/*.png")):
        image = cv2.imread(str(ann).replace("Annotations", "Images"), cv2.IMREAD_COLOR)
        labels = cv2.imread(str(ann), cv2.IMREAD_UNCHANGED)
        if image is None or labels is None or labels.shape != image.shape[:2] or not labels.any():
            continue
        images += 1
        ours = tissue_classes(np.asarray(image, np.uint8), np.asarray(labels > 0))
        for value, label in DFU_CLASSES.items():
            sel = labels == value
            for k, name in names.items():
                confusion[label][name] += int((ours[sel] == k).sum())
    share = {
        label: {k: round(v / max(sum(row.values()), 1), 3) for k, v in row.items()}
        for label, row in confusion.items()
    }
    total = sum(sum(row.values()) for row in confusion.values())
    agree = sum(confusion[label][DFU_TO_OURS[v]] for v, label in DFU_CLASSES.items())
    from shared.wound.tissue import TissueNet
    from shared.wound.train_tissue import accuracy, load

    return {
        "images": images,
        "pixels": total,
        "agreement": round(agree / max(total, 1), 3),
        "share": share,
        # the trained classifier on the crops it never saw, beside the rules on those pixels
        "held_out_test": accuracy(TissueNet.load(), load(root, "Test")),
    }


def run(data: Path, out: Path, area_count: int = 12, only: str | None = None) -> None:
    cv2.setNumThreads(1)

    def area(seed: int) -> dict[str, Any]:
        return area_poses(area_count, seed)

    def segmentation(seed: int) -> dict[str, Any]:
        del seed  # deterministic: the shipped model on fixed images
        split = json.loads((MODEL.parent / "split.json").read_text())
        fuseg = data / "fuseg-train"
        test = [
            (fuseg / "images" / f"{n}.jpg", fuseg / "labels" / f"{n}.png") for n in split["test"]
        ]
        segment(np.asarray(cv2.imread(str(test[0][0])), np.uint8))  # load the model first
        medetec = data / "medetec-224"
        med_pairs = []
        for sub in ("train", "test"):
            for img in sorted((medetec / sub / "images").glob("*")):
                label = next((medetec / sub / "labels").glob(img.stem + ".*"), None)
                if label is not None:
                    med_pairs.append((img, label))
        log = json.loads((MODEL.parent / "train-log.json").read_text())
        epochs = [e for e in log if "epoch" in e]
        return {
            "fuseg_test": evaluate(test),
            "medetec_224": evaluate(med_pairs),
            "training": {
                "epochs": len(epochs),
                "chosen_epoch": max(epochs, key=lambda e: e["validation_dice_256"]),
                "validation_choice": log[-1],
            },
        }

    sections = {
        "segmentation": (segmentation, table),
        "area": (area, area_table),
        "volume": (infected_volume, volume_table),
        "colour": (colour_steadiness, colour_table),
    }
    if only is not None:  # these sections alone (comma-separated), the rest of the file kept
        names = only.split(",")
        unknown = [n for n in names if n not in sections]
        if unknown:
            raise ValueError(f"unknown section {unknown[0]!r} ({', '.join(sections)})")
        result: dict[str, Any] = (
            json.loads(out.read_text()) if out.exists() else {"benchmark": "wound"}
        )
        for name in names:
            compute, show = sections[name]
            result[name] = compute(seed=2026)
            result[name]["date"] = datetime.now(UTC).isoformat(timespec="seconds")
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(result, indent=2) + "\n")
            print(show(result[name]))
        return
    result = {
        "benchmark": "wound",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "segmentation": segmentation(seed=2026),
        "area": area_poses(area_count, seed=2026),
        "healing": healing_series(2000, seed=2026),
        "tissue_dfutissue": tissue_agreement(data / "dfutissue"),
        "volume": infected_volume(seed=2026),
        "colour": colour_steadiness(seed=2026),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(table(result))


def volume_table(volume: dict[str, Any]) -> str:
    """The infected-region rows: volume and 3-D area errors per surface."""
    lines = [
        "| surface | regions (failed) | volume median / p90 error | median per draw "
        "| 3-D area median / p90 error | flat patch mean abs elevation |",
        "|---|---:|---:|---:|---:|---:|",
    ]
    for shape in ("plane", "cylinder"):
        r = volume.get(shape)
        if not r:
            continue
        flat = r["flat_mean_abs_elevation_mm"]
        draws = " / ".join(
            "-" if m is None else f"{m:.1f}" for m in r.get("volume_median_pct_per_capture", [])
        )
        lines.append(
            f"| {shape} | {r['regions']} ({r['failed']}) | {r['volume_median_pct']:.1f} % / "
            f"{r['volume_p90_pct']:.1f} % | {draws or '-'} % | {r['area_3d_median_pct']:.2f} % / "
            f"{r['area_3d_p90_pct']:.2f} % | {'-' if flat is None else f'{flat:.3f} mm'} |"
        )
    return "\n".join(lines)


def area_table(area: dict[str, Any]) -> str:
    """The 3-D area rows: our area and the projected one against the simulator's truth."""
    lines = [
        "| surface | poses | 3-D area median / p95 error | projected area median / p95 |",
        "|---|---:|---:|---:|",
    ]
    for shape, r in area.items():
        if not isinstance(r, dict):
            continue  # the section's date
        ours = f"{r['ours_median_pct']:.2f} % / {r['ours_p95_pct']:.2f} %"
        naive = f"{r['projected_median_pct']:.2f} % / {r['projected_p95_pct']:.2f} %"
        lines.append(f"| {shape} | {r['poses']} | {ours} | {naive} |")
    return "\n".join(lines)


def table(result: dict[str, Any]) -> str:
    """The whole results table, or the segmentation rows alone (``result`` the section)."""
    seg = result.get("segmentation", result)
    lines = [
        "| data set | images | method | pooled Dice | mean Dice | mean IoU | mean precision "
        "| mean recall | ms / 512x512 |",
        "|---|---:|---|---:|---:|---:|---:|---:|---:|",
    ]
    for key, name in (("fuseg_test", "FUSeg test"), ("medetec_224", "Medetec 224")):
        r = seg[key]
        for method in ("ours", "redness-otsu"):
            m = r[method]
            ms = f"{r['ms_per_512px_image']:.0f}" if method == "ours" else "-"
            cells = " | ".join(f"{m[k]:.3f}" for k in ("dice", "iou", "precision", "recall"))
            pooled = f"{r['pooled_dice'][method]:.3f}"
            lines.append(f"| {name} | {r['images']} | {method} | {pooled} | {cells} | {ms} |")
    if "area" not in result:
        return "\n".join(lines)
    lines += ["", area_table(result["area"])]
    lines += [
        "",
        "| visits | healing day median / p90 abs error | 90 % interval coverage |",
        "|---:|---:|---:|",
    ]
    for visits, r in result.get("healing", {}).items():
        cov = (
            "-" if r["interval_coverage_90"] is None else f"{100 * r['interval_coverage_90']:.1f} %"
        )
        err = f"{r['median_abs_error_days']:.1f} / {r['p90_abs_error_days']:.1f} days"
        lines.append(f"| {visits} | {err} | {cov} |")
    if result.get("volume"):
        lines += ["", volume_table(result["volume"])]
    if result.get("colour"):
        lines += ["", colour_table(result["colour"])]
    tissue = result.get("tissue_dfutissue")
    if tissue:
        head = (
            f"Tissue classes vs DFUTissue ({tissue['images']} images, "
            f"{tissue['pixels']} labelled px; agreement {100 * tissue['agreement']:.1f} %):"
        )
        lines += ["", head, "", "| label | granulation | slough | necrosis | other |"]
        lines.append("|---|---:|---:|---:|---:|")
        for label, row in tissue["share"].items():
            cells = " | ".join(
                f"{100 * row[k]:.1f} %" for k in ("granulation", "slough", "necrosis", "other")
            )
            lines.append(f"| {label} | {cells} |")
        held = tissue.get("held_out_test")
        if held:
            rec = ", ".join(f"{k} {100 * v:.1f} %" for k, v in held["recall"].items())
            lines += [
                "",
                f"Trained tissue classifier on DFUTissue's Test crops ({held['pixels']} px, "
                f"never trained on): agreement {100 * held['network']:.1f} % (colour rules on "
                f"the same pixels {100 * held['colour_rules']:.1f} %); recall {rec}.",
            ]
    return "\n".join(lines)
