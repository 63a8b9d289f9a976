"""Benchmark ``deinterlace``: our methods beside FFmpeg's yadif, bwdif and w3fdif.

Quality: every clip in ``../shared/data/video`` is cut into fields (field j from progressive
frame j, top field first), de-interlaced, and compared with the progressive frames:
Y-PSNR over the interpolated rows only (the kept rows are exact for every method), and SSIM
(Gaussian 11x11, sigma 1.5, on the whole frame). Speed: output luma Mpx/s on 1920x1080 (the
first frames of each clip scaled up), one thread each (our numba kernels are serial,
OpenCV set to one thread; FFmpeg filter graph with ``threads=1``, its time including PyAV's
frame conversions), best of three runs after a warm-up, on each clip (the speed of
motion-adaptive filters depends on how much of the picture moves).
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
from shared.vision.deinterlace import METHODS, deinterlace, interlace
from shared.vision.video import read_luma

FFMPEG = {
    "ffmpeg-yadif": ("yadif", "mode=send_field:parity=tff:deint=all"),
    "ffmpeg-bwdif": ("bwdif", "mode=send_field:parity=tff:deint=all"),
    "ffmpeg-w3fdif": ("w3fdif", "filter=complex:mode=field:parity=tff:deint=all"),
}
Frames = list[np.ndarray]


def ffmpeg_deinterlace(frames: Frames, name: str) -> Frames:
    """Bob ``frames`` (gray, TFF) through FFmpeg's filter ``name`` via PyAV, one thread."""
    filt, args = FFMPEG[name]
    return run_filter(frames, filt, args)


def ssim(a: np.ndarray, b: np.ndarray) -> float:
    """Mean SSIM (Wang et al. 2004; Gaussian window 11, sigma 1.5, K = 0.01, 0.03)."""
    x, y = a.astype(np.float64), b.astype(np.float64)
    c1, c2 = (0.01 * 255) ** 2, (0.03 * 255) ** 2

    def blur(z: np.ndarray) -> np.ndarray:
        return cv2.GaussianBlur(z, (11, 11), 1.5)

    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    num = (2 * mx * my + c1) * (2 * sxy + c2)
    return float(np.mean(num / ((mx * mx + my * my + c1) * (sxx + syy + c2))))


def score(outs: Frames, truth: Frames) -> dict[str, float]:
    """Y-PSNR over the interpolated rows (dB) and mean SSIM of the output frames."""
    if len(outs) != len(truth):
        raise RuntimeError(f"{len(outs)} frames out for {len(truth)} fields")
    sq = [
        np.mean((o[1 - j % 2 :: 2].astype(np.float64) - t[1 - j % 2 :: 2]) ** 2)
        for j, (o, t) in enumerate(zip(outs, truth, strict=True))
    ]
    return {
        "psnr_db": round(float(10 * np.log10(255**2 / max(np.mean(sq), 1e-12))), 3),
        "ssim": round(float(np.mean([ssim(o, t) for o, t in zip(outs, truth, strict=True)])), 5),
    }


def runners() -> dict[str, Callable[[Frames], Frames]]:
    """Every method under test by name: ours first, then FFmpeg's."""

    def ours(method: str) -> Callable[[Frames], Frames]:
        return lambda frames: list(deinterlace(frames, method))

    def theirs(name: str) -> Callable[[Frames], Frames]:
        return lambda frames: ffmpeg_deinterlace(frames, name)

    return {m: ours(m) for m in METHODS} | {n: theirs(n) for n in FFMPEG}


def interleaved_speed(
    methods: dict[str, Callable[[Frames], Frames]], frames: Frames, repeat: int = 5
) -> dict[str, dict[str, float]]:
    """Output luma megapixels per second of every method, repetitions interleaved.

    Each repetition runs every method once in turn (ours, then FFmpeg's), so a change in the
    machine's load falls on all of them alike; the best, median and worst rate are kept.
    """
    pixels = 0
    for run in methods.values():
        run(frames[:4])  # warm-up (numba compiles on the first call)
    times: dict[str, list[float]] = {name: [] for name in methods}
    for _ in range(repeat):
        for name, run in methods.items():
            start = time.perf_counter()
            outs = run(frames)
            times[name].append(time.perf_counter() - start)
            pixels = sum(o.size for o in outs)
    return {
        name: {
            "best": round(pixels / min(t) / 1e6, 1),
            "median": round(pixels / float(np.median(t)) / 1e6, 1),
            "worst": round(pixels / max(t) / 1e6, 1),
        }
        for name, t in times.items()
    }


def run(clips: list[Path], speed_frames: int, out: Path) -> None:
    cv2.setNumThreads(1)
    methods = runners()
    quality: dict[str, dict[str, dict[str, float]]] = {}
    for clip in clips:
        truth = read_luma(clip)
        truth = [t[: t.shape[0] // 2 * 2] for t in truth][: len(truth) // 2 * 2]
        inter = list(interlace(truth))
        quality[clip.name] = {name: score(fn(inter), truth) for name, fn in methods.items()}
    speed: dict[str, dict[str, float]] = {}
    spread: dict[str, dict[str, dict[str, float]]] = {}
    for clip in clips:
        first = read_luma(clip, limit=2 * speed_frames)
        scaled = [np.asarray(cv2.resize(f, (1920, 1080)), dtype=np.uint8) for f in first]
        big = list(interlace(scaled))
        spread[clip.name] = interleaved_speed(methods, big)
        speed[clip.name] = {name: v["best"] for name, v in spread[clip.name].items()}
    result: dict[str, Any] = {
        "benchmark": "deinterlace",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "speed_source": f"each clip's first {speed_frames} interlaced frames scaled to 1920x1080",
        "quality": quality,
        "mean_psnr_db": {
            name: round(float(np.mean([quality[c][name]["psnr_db"] for c in quality])), 3)
            for name in methods
        },
        "speed_mpx_s": speed,
        "speed_repetitions": "5, interleaved (every method once per repetition)",
        "speed_spread_mpx_s": spread,
        "default_vs_bwdif_speed": {
            c: round(speed[c]["motion-adaptive"] / speed[c]["ffmpeg-bwdif"], 3) for c in speed
        },
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(table(result))


def table(result: dict[str, Any]) -> str:
    """The Markdown table of a result (PSNR dB / SSIM per clip, mean PSNR, speed)."""
    clips = list(result["quality"])
    ref = result["mean_psnr_db"]["ffmpeg-bwdif"]
    head = (
        "| method | " + " | ".join(f"{c} dB / SSIM" for c in clips) + " | mean PSNR | vs bwdif | "
    )
    head += " | ".join(f"Mpx/s {c} 1080p" for c in clips) + " |"
    lines = [head, "|---|" + "---:|" * (2 * len(clips) + 2)]
    for name, mean in result["mean_psnr_db"].items():
        scores = [result["quality"][c][name] for c in clips]
        cells = [f"{q['psnr_db']:.2f} / {q['ssim']:.4f}" for q in scores]
        lines.append(
            f"| {name} | "
            + " | ".join(cells)
            + f" | {mean:.2f} | {mean - ref:+.2f} dB | "
            + " | ".join(f"{result['speed_mpx_s'][c][name]:.0f}" for c in clips)
            + " |"
        )
    return "\n".join(lines)
