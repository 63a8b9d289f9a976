"""Benchmark ``lossy``: the seed's lossy coder beside x264 (PyAV), the composite ROI frame.

Rate-distortion: the first ``frames`` pictures of every clip in ``../shared/data/video``
(4:2:0 as decoded) at QP 22/27/32/37, GOP 50 (ANCHORS: constant QP): bit rate at the clip's
frame rate, PSNR-Y (mean of the pictures'), SSIM-Y, encode and decode pictures/s on one
core (our numba kernels are serial; x264 and FFmpeg's decoder with one thread). Coders:

- ``seed``: our coder, the default (H.264-style DC in the blocks);
- ``seed-dcplane``: the seed's I pictures as written (DC planes: 5/3 wavelet, zerotrees);
- ``x264-medium``: libx264 preset medium (the anchor of BD-rate);
- ``x264-medium-psnr``: the same with ``--tune psnr`` (no psycho-visual tricks);
- ``x264-seed-tools``: x264 restricted to the seed's tools: 4x4 intra, no 8x8 transform,
  one reference, two B pictures, no weighted prediction.

BD-rate (``bjontegaard``, Akima) of each against x264 medium on PSNR-Y. Also: the I
picture at 50:1 (the seed's claim: 12 bit/px of 4:2:0 over 50 = 0.24 bit/px; the QP whose
size is nearest, PSNR there), the composite (an elliptical ROI of 31 % of the picture:
ROI exact, PSNR-Y outside it, bits of each layer), and the speed musts: the seed coder's
encode rate at 640x480 on one core, and four 720p streams through the libx264 layer at once.
"""

from __future__ import annotations

import json
import math
import os
import threading
import time
from datetime import UTC, datetime
from fractions import Fraction
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from benchmarks.deinterlace import ssim
from shared.codec.composite import CompositeDecoder, CompositeEncoder
from shared.codec.lossy import KIND_I, Planes, SeedDecoder, SeedEncoder, chroma_mask
from shared.vision.video import open_video

QPS = (22, 27, 32, 37)
X264 = {
    "x264-medium": {},
    "x264-medium-psnr": {"tune": "psnr"},
    "x264-seed-tools": {
        "x264-params": "partitions=i4x4,p8x8,b8x8:8x8dct=0:ref=1:bframes=2:b-adapt=0:weightp=0"
    },
}


def load(path: Path, frames: int) -> tuple[list[Planes], float]:
    out: list[Planes] = []
    with open_video(path) as (header, pictures):
        for planes in pictures:
            out.append([np.ascontiguousarray(p) for p in planes])
            if len(out) >= frames:
                break
    return out, header.rate[0] / header.rate[1]


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) - b) ** 2))
    return 10 * math.log10(255**2 / max(mse, 1e-10))


def _quality(decoded: list[Planes], truth: list[Planes]) -> tuple[float, float]:
    p = [psnr(d[0], t[0]) for d, t in zip(decoded, truth, strict=True)]
    s = [ssim(d[0], t[0]) for d, t in zip(decoded[::5], truth[::5], strict=True)]
    return float(np.mean(p)), float(np.mean(s))


def seed_point(frames: list[Planes], fps: float, qp: int, dc_mode: str) -> dict[str, Any]:
    h, w = frames[0][0].shape
    enc = SeedEncoder(w, h, qp=qp, gop=50, dc_mode=dc_mode)
    t0 = time.process_time()
    units = []
    for f in frames:
        units += enc.encode(f)
    units += enc.flush()
    t_enc = time.process_time() - t0
    dec = SeedDecoder()
    t0 = time.process_time()
    got = {d.frame: d for d in (dec.decode(u.data) for u in units)}
    t_dec = time.process_time() - t0
    exact = all(
        all(np.array_equal(a, b) for a, b in zip(got[u.frame].planes, u.planes, strict=True))
        for u in units
    )
    decoded = [got[i].planes for i in range(len(frames))]
    p, s = _quality(decoded, frames)
    bits = 8 * sum(len(u.data) for u in units)
    return {
        "qp": qp,
        "kbps": round(bits / len(frames) * fps / 1000, 2),
        "psnr_y": round(p, 3),
        "ssim_y": round(s, 5),
        "encode_fps": round(len(frames) / t_enc, 2),
        "decode_fps": round(len(frames) / t_dec, 2),
        "decoder_matches_encoder": exact,
        "i_pictures": sum(u.kind == KIND_I for u in units),
    }


def x264_encode(
    frames: list[Planes], qp: int, extra: dict[str, str], gop: int = 50, intra_only: bool = False
) -> tuple[list[bytes], float]:
    import av

    from shared.codec.x264 import planes_to_frame

    h, w = frames[0][0].shape
    ctx = av.CodecContext.create("libx264", "w")
    ctx.width, ctx.height, ctx.pix_fmt = w, h, "yuv420p"
    ctx.time_base = Fraction(1, 25)
    ctx.framerate = Fraction(25)
    options = {
        "preset": "medium",
        "qp": str(qp),
        "g": "1" if intra_only else str(gop),
        "threads": "1",
    }
    options.update(extra)
    ctx.options = options
    packets = []
    t0 = time.process_time()
    for i, f in enumerate(frames):
        frame = planes_to_frame(f)
        frame.pts = i
        packets += ctx.encode(frame)
    packets += ctx.encode(None)
    return [bytes(p) for p in packets], time.process_time() - t0


def h264_decode(packets: list[bytes]) -> tuple[list[Planes], float]:
    import av

    from shared.codec.x264 import frame_to_planes

    dec = av.CodecContext.create("h264", "r")
    dec.thread_count = 1
    out = []
    t0 = time.process_time()
    for p in packets:
        out += dec.decode(av.Packet(p))
    out += dec.decode(None)
    t = time.process_time() - t0
    return [frame_to_planes(f) for f in out], t


def x264_point(frames: list[Planes], fps: float, qp: int, extra: dict[str, str]) -> dict[str, Any]:
    packets, t_enc = x264_encode(frames, qp, extra)
    decoded, t_dec = h264_decode(packets)
    p, s = _quality(decoded, frames)
    bits = 8 * sum(len(x) for x in packets)
    return {
        "qp": qp,
        "kbps": round(bits / len(frames) * fps / 1000, 2),
        "psnr_y": round(p, 3),
        "ssim_y": round(s, 5),
        "encode_fps": round(len(frames) / t_enc, 2),
        "decode_fps": round(len(frames) / t_dec, 2),
    }


def bd_rate(anchor: list[dict[str, Any]], test: list[dict[str, Any]]) -> float | None:
    """BD-rate (%) of ``test`` against ``anchor`` on PSNR-Y, over the PSNR range they share;
    ``None`` where a curve is not monotonic (the integral is then meaningless)."""
    import warnings

    import bjontegaard

    a = sorted(anchor, key=lambda p: p["kbps"])
    t = sorted(test, key=lambda p: p["kbps"])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            value = bjontegaard.bd_rate(
                [p["kbps"] for p in a], [p["psnr_y"] for p in a],
                [p["kbps"] for p in t], [p["psnr_y"] for p in t],
                method="akima", min_overlap=0,
            )  # fmt: skip
        except ValueError:
            return None
    return round(float(value), 2)


def intra_at_50(frames: list[Planes]) -> dict[str, Any]:
    """The I picture nearest 50:1 (0.24 bit/px of 4:2:0): its QP, ratio and PSNR-Y, on the
    clip's most detailed picture (the largest luma standard deviation; a clip may open
    on black)."""
    picture = max(frames, key=lambda f: float(np.std(f[0])))
    h, w = picture[0].shape
    raw_bits = 12 * h * w
    out: dict[str, Any] = {}
    for name in ("seed", "seed-dcplane", "x264-medium"):
        best = None
        for qp in range(10, 52):
            if name.startswith("seed"):
                enc = SeedEncoder(
                    w,
                    h,
                    qp=qp + 3,
                    gop=1,
                    bframes=0,
                    dc_mode="plane" if name == "seed-dcplane" else "block",
                )
                u = enc.encode(picture)[0]  # I pictures run at QP - 3
                bits, rec = 8 * len(u.data), u.planes
            else:
                packets, _ = x264_encode([picture], qp, {}, intra_only=True)
                bits = 8 * sum(len(p) for p in packets)
                rec = h264_decode(packets)[0][0]
            ratio = raw_bits / bits
            cand = {
                "qp": qp,
                "ratio": round(ratio, 1),
                "psnr_y": round(psnr(rec[0], picture[0]), 2),
            }
            if best is None or abs(math.log(ratio / 50)) < abs(math.log(best["ratio"] / 50)):
                best = cand
            if ratio > 60:
                break
        out[name] = best
    return out


def composite_point(frames: list[Planes], fps: float, codec: str) -> dict[str, Any]:
    h, w = frames[0][0].shape
    yy, xx = np.mgrid[:h, :w]
    mask = ((yy - h / 2) / (0.3 * h)) ** 2 + ((xx - w / 2) / (0.33 * w)) ** 2 < 1
    enc = CompositeEncoder(w, h, codec=codec, qp=27, gop=50)  # type: ignore[arg-type]
    units = []
    for f in frames:
        units += enc.encode(f, mask)
    units += enc.flush()
    dec = CompositeDecoder()
    got = {o.frame: o for o in (dec.decode(u.data) for u in units)}
    cm = chroma_mask(mask)
    exact = all(
        np.array_equal(got[i].planes[c][m], f[c][m])
        for i, f in enumerate(frames)
        for c, m in ((0, mask), (1, cm), (2, cm))
    )
    outside = float(
        np.mean([psnr(got[i].planes[0][~mask], f[0][~mask]) for i, f in enumerate(frames)])
    )
    per = fps / len(frames) / 1000
    return {
        "roi_share": round(float(mask.mean()), 3),
        "roi_exact": bool(exact),
        "psnr_y_outside": round(outside, 3),
        "lossless_kbps": round(8 * sum(u.lossless_bytes for u in units) * per, 1),
        "lossy_kbps": round(8 * sum(u.lossy_bytes for u in units) * per, 1),
    }


def _scale(planes: Planes, w: int, h: int) -> Planes:
    """4:2:0 ``planes`` resized to a ``w`` x ``h`` picture (area interpolation)."""
    out = []
    for i, p in enumerate(planes):
        size = (w, h) if i == 0 else (w // 2, h // 2)
        out.append(np.asarray(cv2.resize(p, size, interpolation=cv2.INTER_AREA), np.uint8))
    return out


def seed_speed(frames: list[Planes], size: tuple[int, int] = (640, 480)) -> dict[str, Any]:
    w, h = size
    scaled = [_scale(f, w, h) for f in frames]
    enc = SeedEncoder(w, h, qp=27, gop=50)
    t0 = time.process_time()
    n = 0
    for f in scaled:
        n += len(enc.encode(f))
    n += len(enc.flush())
    t = time.process_time() - t0
    return {
        "size": f"{w}x{h}",
        "qp": 27,
        "frames": len(scaled),
        "encode_fps_one_core": round(len(scaled) / t, 2),
    }


def x264_streams(
    frames: list[Planes],
    streams: int = 4,
    size: tuple[int, int] = (1280, 720),
    preset: str = "veryfast",
    seconds_of_video: int = 3,
) -> dict[str, Any]:
    """``streams`` 720p30 encoders at once through the composite's libx264 layer (no ROI),
    one thread each: wall-clock pictures/s per stream."""
    w, h = size
    n = 30 * seconds_of_video
    src = [_scale(f, w, h) for f in frames[:n]]
    while len(src) < n:
        src += src[: n - len(src)]
    done = [0] * streams

    def work(k: int) -> None:
        enc = CompositeEncoder(w, h, codec="x264", qp=27, gop=50, fps=30.0, preset=preset)
        for f in src:
            enc.encode(f)
            done[k] += 1

    threads = [threading.Thread(target=work, args=(k,)) for k in range(streams)]
    t0 = time.perf_counter()
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    fps = n / wall
    return {
        "streams": streams,
        "size": f"{w}x{h}",
        "preset": preset,
        "frames_each": n,
        "fps_per_stream": round(fps, 1),
        "real_time": fps >= 30.0,
        "cores": os.cpu_count(),
    }


def run(clips: list[Path], frames: int, out: Path) -> None:
    cv2.setNumThreads(1)
    results: dict[str, Any] = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "frames_per_clip": frames,
        "qps": list(QPS),
        "clips": {},
    }
    for path in clips:
        pictures, fps = load(path, frames)
        h, w = pictures[0][0].shape
        entry: dict[str, Any] = {"size": f"{w}x{h}", "fps": round(fps, 3), "coders": {}}
        coders = entry["coders"]
        coders["seed"] = [seed_point(pictures, fps, q, "block") for q in QPS]
        coders["seed-dcplane"] = [seed_point(pictures, fps, q, "plane") for q in QPS]
        for name, extra in X264.items():
            coders[name] = [x264_point(pictures, fps, q, extra) for q in QPS]
        entry["bd_rate_vs_x264_medium_pct"] = {
            k: bd_rate(coders["x264-medium"], v) for k, v in coders.items() if k != "x264-medium"
        }
        entry["intra_50_to_1"] = intra_at_50(pictures)
        entry["composite"] = {c: composite_point(pictures[:50], fps, c) for c in ("seed", "x264")}
        results["clips"][path.name] = entry
        print(path.name, json.dumps(entry["bd_rate_vs_x264_medium_pct"]), flush=True)
    first, _ = load(clips[0], 90)
    results["speed"] = {
        "seed_640x480": seed_speed(first[:60]),
        "seed_1920x1080": seed_speed(first[:10], (1920, 1080)),
        "x264_4x720p": x264_streams(first),
        "x264_1x1080p": x264_streams(first, streams=1, size=(1920, 1080), preset="veryfast"),
    }
    for name in ("seed", "seed-dcplane", "x264-seed-tools"):
        bd = [e["bd_rate_vs_x264_medium_pct"][name] for e in results["clips"].values()]
        results[f"{name}_bd_rate_mean_pct"] = None if None in bd else round(float(np.mean(bd)), 2)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    _print_table(results)


def _print_table(r: dict[str, Any]) -> None:
    print("| clip | coder | kbps @ QP 22/27/32/37 | PSNR-Y dB | enc fps | BD-rate vs x264 medium |")
    print("|---|---|---|---|---:|---:|")
    for clip, e in r["clips"].items():
        for name, pts in e["coders"].items():
            bd = e["bd_rate_vs_x264_medium_pct"].get(name)
            kbps = " / ".join(f"{p['kbps']:.0f}" for p in pts)
            quality = " / ".join(f"{p['psnr_y']:.2f}" for p in pts)
            fps = np.mean([p["encode_fps"] for p in pts])
            ratio = "-" if bd is None else f"{bd:+.1f} %"
            print(f"| {clip} | {name} | {kbps} | {quality} | {fps:.1f} | {ratio} |")
    print(json.dumps(r["speed"]))
