"""Benchmark ``denoise``: the temporal denoise stage beside FFmpeg's atadenoise and fftdnoiz
(hqdn3d, GPL, is not in PyAV's build) and OpenCV's non-local means, and what it does to the
bits and the distance.

Clips (luma for the quality, 640x480 unless said):

- ``sim``: the simulator's camera 1 (``robot_client.sources.SimSource``, the default patient:
  breathing 2 mm every 4 s), rendered with its own sensor noise and again noise-free (the
  truth); also the noise-free clip with Gaussian noise of a known sigma added;
- ``sim-deep-breath``: the same patient breathing 10 mm every 2 s (more motion);
- ``Megamind``: the first frames of ``../shared/data/video/Megamind.avi`` (real motion), the
  decoded frames the truth, Gaussian noise of a known sigma added.

Quality: Y-PSNR against the truth over all frames but the first (before = the noisy input),
and over the *moving region* only: the pixels whose truth changed by more than 3 levels
since the previous frame (where a temporal filter would leave ghosts or trails), and the
*strong* region, changed by more than 20 levels (an edge crossing the pixel). Speed:
luma Mpx/s on one core (numba kernels serial, OpenCV one thread, FFmpeg's graph with
``threads=1``, its time including PyAV's frame conversions), best of 3 after a warm-up.
OpenCV's ``fastNlMeansDenoisingMulti`` (5-frame window, ``h = 1.2 sigma``) runs on a few
frames only (slow): its PSNR is over those frames, ours beside it over the same frames.

Bits (the sim clips, 4:2:0): the lossless layer as the composite codes it
(``shared.codec.lossless.encode_masked``, the centred 25 % rectangle ROI) and libx264 at the
robot's settings (preset superfast, constant QP 27, GOP of one second), bytes per picture,
on the noisy pictures, the denoised ones and the noise-free truth.

Distance: measurement sets of the simulator (every frame a laser frame), measured by the
daemon's ``measure_distance`` on the raw and the denoised sets, error against the
simulator's truth.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from benchmarks.ffmpeg_filter import run_filter
from shared.vision.denoise import DEFAULT_METHOD, METHODS, TemporalDenoiser

Frames = list[np.ndarray]
#: FFmpeg's temporal denoisers in PyAV's (LGPL) build: hqdn3d, a GPL filter, is not in it.
#: atadenoise with its defaults (thresholds 0.02 of the range, 9 frames); fftdnoiz (3-D
#: FFT, one frame either side) at a fixed sigma of 4 levels.
FFMPEG = {
    "ffmpeg-atadenoise": ("atadenoise", ""),
    "ffmpeg-fftdnoiz": ("fftdnoiz", "sigma=4:prev=1:next=1"),
}
MOVING_LEVELS = 3.0
#: A strong change (an edge moving across the pixel): the ghosting check proper.
STRONG_LEVELS = 20.0


def ffmpeg_filter(frames: Frames, name: str) -> Frames:
    """``frames`` (gray) through FFmpeg's filter ``name`` (default options) via PyAV."""
    filt, args = FFMPEG[name]
    return run_filter(frames, filt, args)


def ours(frames: Frames, method: str) -> Frames:
    engine = TemporalDenoiser(method)
    return [engine((f,))[0] for f in frames]


def runners() -> dict[str, Callable[[Frames], Frames]]:
    def mine(m: str) -> Callable[[Frames], Frames]:
        return lambda frames: ours(frames, m)

    def theirs(n: str) -> Callable[[Frames], Frames]:
        return lambda frames: ffmpeg_filter(frames, n)

    return {m: mine(m) for m in METHODS} | {n: theirs(n) for n in FFMPEG}


def psnr(a: Frames, b: Frames, masks: list[np.ndarray] | None = None) -> float:
    """Y-PSNR (dB) of ``a`` against ``b`` over all pixels (or those under ``masks``)."""
    se, n = 0.0, 0
    for i, (x, y) in enumerate(zip(a, b, strict=True)):
        d = x.astype(np.float64) - y
        if masks is not None:
            d = d[masks[i]]
        se += float(np.sum(d * d))
        n += d.size
    return round(float(10 * np.log10(255.0**2 / max(se / max(n, 1), 1e-12))), 3)


def moving_masks(truth: Frames, levels: float = MOVING_LEVELS) -> list[np.ndarray]:
    """Per frame from the second: where the truth changed by more than ``levels``."""
    return [
        np.abs(t.astype(np.int16) - p.astype(np.int16)) > levels
        for p, t in zip(truth[:-1], truth[1:], strict=True)
    ]


def add_noise(frames: Frames, sigma: float, seed: int) -> Frames:
    rng = np.random.default_rng(seed)
    return [
        np.asarray(np.clip(np.rint(f + rng.normal(0, sigma, f.shape)), 0, 255), np.uint8)
        for f in frames
    ]


def sim_clip(frames: int, breathing: tuple[float, float] | None, laser: bool = False) -> Any:
    """(noisy sets, clean sets, source): camera pictures of ``frames`` sets of the simulator,
    with its sensor noise and noise-free (the same moments)."""
    from robot_client.sources import SimSource
    from shared.sim.scene import Patient

    patient = None
    if breathing is not None:
        patient = Patient(shape="plane", distance_mm=600.0, tilt_deg=(6.0, -4.0),
                          breathing_mm=breathing[0], breathing_s=breathing[1])  # fmt: skip
    src = SimSource(visit_seconds=frames / 15.0, fps=15.0, realtime=False, supersample=1,
                    laser_every=1 if laser else 10**6, patient=patient, seed=11)  # fmt: skip
    noisy = [src.frame(i) for i in range(frames)]
    truths = [src.truth_distance(i / 15.0) for i in range(frames)]
    src._noise = lambda bank, shape: np.zeros(shape, np.float32)  # type: ignore[method-assign]
    clean = [src.frame(i) for i in range(frames)]
    return noisy, clean, src, truths


def quality(noisy: Frames, truth: Frames, methods: dict[str, Callable[[Frames], Frames]]) -> Any:
    masks = moving_masks(truth)
    strong = moving_masks(truth, STRONG_LEVELS)
    row: dict[str, Any] = {
        "moving_share": round(float(np.mean([m.mean() for m in masks])), 4),
        "strong_share": round(float(np.mean([m.mean() for m in strong])), 4),
    }
    for name, fn in {"input": lambda frames: frames, **methods}.items():
        out = fn(noisy)
        row[name] = {
            "psnr_db": psnr(out[1:], truth[1:]),
            "moving_psnr_db": psnr(out[1:], truth[1:], masks),
            "strong_psnr_db": psnr(out[1:], truth[1:], strong) if any(m.any() for m in strong)
            else None,
        }  # fmt: skip
    return row


def nlmeans(noisy: Frames, truth: Frames, sigma: float, count: int) -> dict[str, Any]:
    """OpenCV's fastNlMeansDenoisingMulti on ``count`` frames (window 5) from the 3rd."""
    h = 1.2 * sigma
    outs, took = [], 0.0
    centres = list(range(2, 2 + count))
    for c in centres:
        start = time.perf_counter()
        outs.append(np.asarray(cv2.fastNlMeansDenoisingMulti(noisy, c, 5, None, h, 7, 21)))
        took += time.perf_counter() - start
    ref = [truth[c] for c in centres]
    mine = ours(noisy[: centres[-1] + 1], DEFAULT_METHOD)
    return {
        "frames": centres,
        "h": round(h, 2),
        "psnr_db": psnr(outs, ref),
        f"{DEFAULT_METHOD}_psnr_db_same_frames": psnr([mine[c] for c in centres], ref),
        "mpx_s": round(sum(o.size for o in outs) / took / 1e6, 3),
    }


def speed(methods: dict[str, Callable[[Frames], Frames]], frames: Frames) -> dict[str, float]:
    for fn in methods.values():
        fn(frames[:4])  # warm-up (numba compiles on the first call)
    best = dict.fromkeys(methods, float("inf"))
    for _ in range(3):
        for name, fn in methods.items():
            start = time.perf_counter()
            fn(frames)
            best[name] = min(best[name], time.perf_counter() - start)
    pixels = sum(f.size for f in frames)
    return {name: round(pixels / t / 1e6, 1) for name, t in best.items()}


def bits(sets: list[list[Any]], fps: float = 15.0) -> dict[str, float]:
    """Bytes per picture of camera 1's pictures: the lossless layer on the centred 25 %
    rectangle (as the composite codes it) and libx264 at the robot's settings."""
    from shared.codec.lossless import encode_masked
    from shared.codec.x264 import X264Encoder

    planes = [s[0].planes for s in sets]
    h, w = planes[0][0].shape
    mask = np.zeros((h, w), np.bool_)
    mask[h // 4 : h // 4 + h // 2, w // 4 : w // 4 + w // 2] = True
    cmask = np.ascontiguousarray(mask[::2, ::2])
    masks = [mask, cmask, cmask]
    lossless = [len(encode_masked(list(p), masks)) for p in planes]
    enc = X264Encoder(w, h, fps, None, preset="superfast", gop=round(fps), qp=27)
    x264 = [len(enc.encode_planes(list(p))[0]) for p in planes]
    return {
        "lossless_roi_bytes": round(float(np.mean(lossless)), 1),
        "x264_bytes": round(float(np.mean(x264)), 1),
    }


def denoised_sets(sets: list[list[Any]]) -> list[list[Any]]:
    from robot_client.sources import PictureDenoiser

    stage = PictureDenoiser(DEFAULT_METHOD)
    return [[stage(p) for p in s] for s in sets]


def with_noise(sets: list[list[Any]], sigma: float, seed: int) -> list[list[Any]]:
    """Every plane of ``sets`` with Gaussian noise (luma ``sigma``, chroma ``sigma / 2``)."""
    import dataclasses

    rng = np.random.default_rng(seed)

    def noisy(p: np.ndarray, s: float) -> np.ndarray:
        return np.asarray(np.clip(np.rint(p + rng.normal(0, s, p.shape)), 0, 255), np.uint8)

    return [
        [dataclasses.replace(p, planes=(noisy(p.planes[0], sigma), noisy(p.planes[1], sigma / 2),
                                        noisy(p.planes[2], sigma / 2))) for p in s]
        for s in sets
    ]  # fmt: skip


def distance(sets: int) -> dict[str, Any]:
    """Distance error of raw and denoised measurement sets against the truth (mm)."""
    from robot_client.pipeline import measure_distance

    noisy, _, src, truths = sim_clip(sets, None, laser=True)
    out: dict[str, Any] = {"sets": sets}
    for name, data in (("raw", noisy), (DEFAULT_METHOD, denoised_sets(noisy))):
        errs = []
        for s, truth in zip(data, truths, strict=True):
            got = measure_distance(s, src.rig)
            if got is not None:
                errs.append(abs(got["distance_mm"] - truth))
        out[name] = {
            "measured": len(errs),
            "mean_abs_error_mm": round(float(np.mean(errs)), 4) if errs else None,
            "max_abs_error_mm": round(float(np.max(errs)), 4) if errs else None,
        }
    return out


def run(frames: int, sigmas: list[float], megamind: Path | None, out: Path) -> None:
    cv2.setNumThreads(1)
    methods = runners()
    result: dict[str, Any] = {
        "benchmark": "denoise",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "default_method": DEFAULT_METHOD,
        "frames": frames,
        "moving_region": f"pixels whose truth changed by more than {MOVING_LEVELS} levels",
        "strong_region": f"pixels whose truth changed by more than {STRONG_LEVELS} levels",
        "quality": {},
        "bits": {},
    }
    clips: dict[str, tuple[list[list[Any]], list[list[Any]]]] = {}
    for clip, breathing in (("sim", None), ("sim-deep-breath", (10.0, 2.0))):
        noisy, clean, _, _ = sim_clip(frames, breathing)
        clips[clip] = (noisy, clean)
        truth = [s[0].planes[0] for s in clean]
        q = result["quality"]
        q[f"{clip} (sim noise)"] = quality([s[0].planes[0] for s in noisy], truth, methods)
        for sigma in sigmas:
            q[f"{clip} sigma {sigma:g}"] = quality(add_noise(truth, sigma, 1), truth, methods)
    if megamind is not None and megamind.exists():
        from shared.vision.video import read_luma

        truth = [np.ascontiguousarray(f) for f in read_luma(megamind, limit=frames)]
        for sigma in sigmas:
            noisy_y = add_noise(truth, sigma, 2)
            result["quality"][f"{megamind.stem} sigma {sigma:g}"] = quality(noisy_y, truth, methods)
        result["megamind_size"] = list(truth[0].shape[::-1])
    noisy, clean = clips["sim"]
    truth = [s[0].planes[0] for s in clean]
    sigma = max(sigmas)
    result["nlmeans"] = nlmeans(add_noise(truth, sigma, 1), truth, sigma, 3)
    result["nlmeans"]["sigma"] = sigma
    result["speed_mpx_s"] = speed(methods, add_noise(truth, sigma, 3))
    for clip, (noisy, clean) in clips.items():
        conditions = {"sim noise": noisy, **{f"sigma {s:g}": with_noise(clean, s, 4)
                                             for s in sigmas}}  # fmt: skip
        b: dict[str, Any] = {"truth": bits(clean)}
        for name, sets in conditions.items():
            b[name] = {"input": bits(sets), DEFAULT_METHOD: bits(denoised_sets(sets))}
        result["bits"][clip] = b
    result["distance"] = distance(20)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(table(result))


def table(result: dict[str, Any]) -> str:
    """Markdown tables: PSNR whole / moving region per condition; bits; speed."""
    names = [n for n in next(iter(result["quality"].values())) if not n.endswith("_share")]
    lines = ["| clip | moving / strong | " + " | ".join(names) + " |",
             "|---|---:|" + "---:|" * len(names)]  # fmt: skip

    def cell(q: dict[str, Any]) -> str:
        strong = "-" if q["strong_psnr_db"] is None else f"{q['strong_psnr_db']:.2f}"
        return f"{q['psnr_db']:.2f} / {q['moving_psnr_db']:.2f} / {strong}"

    for clip, row in result["quality"].items():
        share = f"{100 * row['moving_share']:.1f} / {100 * row['strong_share']:.2f} %"
        lines.append(f"| {clip} | {share} | " + " | ".join(cell(row[n]) for n in names) + " |")
    rates = result["speed_mpx_s"]
    lines += ["", "| speed Mpx/s (1 core) | " + " | ".join(rates) + " |",
              "|---|" + "---:|" * len(rates),
              "| | " + " | ".join(str(v) for v in rates.values()) + " |"]  # fmt: skip
    nl = result["nlmeans"]
    lines += ["", f"nlmeans (sigma {nl['sigma']:g}, frames {nl['frames']}): {nl['psnr_db']:.2f} dB "
              f"vs {DEFAULT_METHOD} {nl[f'{DEFAULT_METHOD}_psnr_db_same_frames']:.2f} dB, "
              f"{nl['mpx_s']} Mpx/s"]  # fmt: skip
    lines += ["", "| clip | condition | lossless ROI B in / denoised | x264 B in / denoised |",
              "|---|---|---:|---:|"]  # fmt: skip
    for clip, b in result["bits"].items():
        t = b["truth"]
        lines.append(f"| {clip} | truth | {t['lossless_roi_bytes']:.0f} | {t['x264_bytes']:.0f} |")
        for cond, v in b.items():
            if cond == "truth":
                continue
            i, d = v["input"], v[DEFAULT_METHOD]
            lines.append(f"| {clip} | {cond} | {i['lossless_roi_bytes']:.0f} / "
                         f"{d['lossless_roi_bytes']:.0f} | {i['x264_bytes']:.0f} / "
                         f"{d['x264_bytes']:.0f} |")  # fmt: skip
    dist = result["distance"]
    lines += ["", "distance error (mm, mean / max): raw "
              f"{dist['raw']['mean_abs_error_mm']} / {dist['raw']['max_abs_error_mm']}, "
              f"{DEFAULT_METHOD} {dist[DEFAULT_METHOD]['mean_abs_error_mm']} / "
              f"{dist[DEFAULT_METHOD]['max_abs_error_mm']}"]  # fmt: skip
    return "\n".join(lines)
