"""Benchmark ``lossless``: the seed's ROI coder (each variant) beside PNG, JPEG-LS, JPEG 2000,
WebP lossless, JPEG XL lossless (imagecodecs) and FFV1 (PyAV), on ``../shared/data/images``.

Every coded image is decoded and compared bit for bit (a mismatch aborts the run). Our
coder also codes each image under a polygon ROI (a quadrilateral over ~40 % of the image)
and checks that round trip. Speed: M samples/s (pixels x channels) of encode and decode,
one thread, each image coded once after a warm-up of the compiled kernels.

Sets (CLARIFICATIONS.md): ``classic-gray`` = waterloo barb, boat, bridge, camera, goldhill2,
lena2, mandrill, peppers2, zelda; ``synthetic`` = text, circles, slope, squares, crosses,
horiz, montage, frymire; ``washsat`` alone; ``colour`` = the other colour images;
``other-gray`` = the remaining gray images.

The seed's letter beside the default (issue 17): ``seed-ml`` the residual estimate the most
probable residual of the (W, N, NW, NE) context, ``seed-joint4`` four residuals one symbol
over the full alphabet (8 per component, escape beyond), ``seed-ml-joint4`` both.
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

from shared.codec.lossless import LosslessOptions, decode, encode
from shared.codec.masks import polygon_mask

CLASSIC = (
    "barb",
    "boat",
    "bridge",
    "camera",
    "goldhill2",
    "lena2",
    "mandrill",
    "peppers2",
    "zelda",
)
SYNTHETIC = ("text", "circles", "slope", "squares", "crosses", "horiz", "montage", "frymire")
OURS = {
    "ours": LosslessOptions(),
    "ours-gap": LosslessOptions(predictor="gap"),
    "ours-med": LosslessOptions(predictor="med"),
    "ours-no-correction": LosslessOptions(correction=False),
    "ours-joint4": LosslessOptions(joint=True),
    "seed-ml": LosslessOptions(estimate="ml"),
    "seed-joint4": LosslessOptions(joint=True, joint_alphabet="full"),
    "seed-ml-joint4": LosslessOptions(estimate="ml", joint=True, joint_alphabet="full"),
}
Image = np.ndarray
Codec = tuple[Callable[[Image], bytes], Callable[[bytes, Image], Image]]


def load(path: Path) -> Image:
    """8-bit gray (H, W), or RGB (H, W, 3) when the channels differ."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise RuntimeError(f"cannot read {path}")
    if image.ndim == 3:
        image = image[..., :3]
        if np.array_equal(image[..., 0], image[..., 1]) and np.array_equal(
            image[..., 1], image[..., 2]
        ):
            return np.ascontiguousarray(image[..., 0])
        return np.ascontiguousarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    return np.ascontiguousarray(image)


def image_set(path: Path, image: Image) -> str:
    name = path.stem
    if path.parent.name == "waterloo" and name in CLASSIC:
        return "classic-gray"
    if path.parent.name == "waterloo" and name in SYNTHETIC:
        return "synthetic"
    if name == "washsat":
        return "washsat"
    return "colour" if image.ndim == 3 else "other-gray"


def ffv1_round_trip(image: Image) -> tuple[int, Image]:
    """FFV1 (level 3, large contexts, one thread) in Matroska in memory: (payload bytes:
    packets plus codec header, the decoded image)."""
    import io

    import av

    gray = image.ndim == 2
    fmt = "gray" if gray else "bgr0"  # FFV1 codes RGB through its own RCT
    buf = io.BytesIO()
    with av.open(buf, "w", format="matroska") as container:
        stream = container.add_stream("ffv1", rate=25)
        stream.width, stream.height, stream.pix_fmt = image.shape[1], image.shape[0], fmt
        stream.codec_context.options = {"level": "3", "context": "1"}
        stream.codec_context.thread_count = 1
        planes = (
            image if gray else np.dstack([image[..., ::-1], np.zeros(image.shape[:2], np.uint8)])
        )
        frame = av.VideoFrame.from_ndarray(planes, format="gray" if gray else "bgra")
        frame = frame if gray else frame.reformat(format="bgr0")  # packed: drops alpha only
        size = 0
        for packet in [*stream.encode(frame), *stream.encode(None)]:
            size += packet.size
            container.mux(packet)
        size += len(bytes(stream.codec_context.extradata or b""))
    buf.seek(0)
    with av.open(buf, "r") as container:
        decoded = next(container.decode(video=0)).to_ndarray(format="gray" if gray else "bgra")
    back = decoded if gray else np.ascontiguousarray(decoded[..., 2::-1])
    return size, back


def anchors() -> dict[str, Codec]:
    import imagecodecs as ic

    def j2k(img: Image) -> bytes:
        return bytes(
            ic.jpeg2k_encode(img, level=0, reversible=True, mct=img.ndim == 3, numthreads=1)
        )

    return {
        "png": (lambda img: bytes(ic.png_encode(img, level=9)), lambda b, _: ic.png_decode(b)),
        "jpeg-ls": (lambda img: bytes(ic.jpegls_encode(img)), lambda b, _: ic.jpegls_decode(b)),
        "jpeg2000": (j2k, lambda b, _: ic.jpeg2k_decode(b)),
        "webp-lossless": (
            lambda img: bytes(ic.webp_encode(_rgb(img), level=100, lossless=True, method=6)),
            lambda b, img: _webp_decode(ic, b, img),
        ),
        "jpegxl-e7": (
            lambda img: bytes(ic.jpegxl_encode(img, lossless=True, effort=7, numthreads=1)),
            lambda b, _: ic.jpegxl_decode(b),
        ),
    }


def _rgb(img: Image) -> Image:
    """WebP codes RGB only: gray goes in as three equal channels."""
    return img if img.ndim == 3 else np.ascontiguousarray(np.stack([img] * 3, axis=-1))


def _webp_decode(ic: Any, data: bytes, like: Image) -> Image:
    out = np.asarray(ic.webp_decode(data))
    return out[..., 0] if like.ndim == 2 and out.ndim == 3 else out


def roi_for(shape: tuple[int, ...]) -> np.ndarray:
    h, w = shape[:2]
    return polygon_mask(
        (h, w),
        [(0.2 * w, 0.15 * h), (0.85 * w, 0.25 * h), (0.75 * w, 0.85 * h), (0.15 * w, 0.7 * h)],
    )


def run(images: list[Path], out: Path) -> None:
    cv2.setNumThreads(1)
    warm = np.zeros((16, 16), np.uint8)
    for opts in OURS.values():  # compile every kernel before timing
        decode(encode(warm, None, opts))
        decode(encode(np.zeros((16, 16, 3), np.uint8), None, opts))
    rows: list[dict[str, Any]] = []
    codecs = anchors()
    for path in images:
        image = load(path)
        samples = image.size
        pixels = image.shape[0] * image.shape[1]
        row: dict[str, Any] = {
            "image": f"{path.parent.name}/{path.name}",
            "set": image_set(path, image),
            "pixels": pixels,
            "channels": 1 if image.ndim == 2 else 3,
            "bits": {},
            "encode_ms": {},
            "decode_ms": {},
        }
        for name, opts in OURS.items():
            t0 = time.perf_counter()
            data = encode(image, None, opts)
            t1 = time.perf_counter()
            back = decode(data).image
            t2 = time.perf_counter()
            if not np.array_equal(back, image):
                raise RuntimeError(f"{name} is not lossless on {path}")
            row["bits"][name] = 8 * len(data)
            row["encode_ms"][name] = 1e3 * (t1 - t0)
            row["decode_ms"][name] = 1e3 * (t2 - t1)
        mask = roi_for(image.shape)
        roi = decode(encode(image, mask))
        if not (np.array_equal(roi.image[mask], image[mask]) and np.array_equal(roi.mask, mask)):
            raise RuntimeError(f"the ROI round trip is not exact on {path}")
        row["roi_pixels"] = int(mask.sum())
        row["roi_bits"] = 8 * len(encode(image, mask))
        for name, (enc, dec) in codecs.items():
            t0 = time.perf_counter()
            data = enc(image)
            t1 = time.perf_counter()
            back = np.asarray(dec(data, image))
            t2 = time.perf_counter()
            if back.shape != image.shape or not np.array_equal(back, image):
                raise RuntimeError(f"{name} did not round-trip {path}")
            row["bits"][name] = 8 * len(data)
            row["encode_ms"][name] = 1e3 * (t1 - t0)
            row["decode_ms"][name] = 1e3 * (t2 - t1)
        t0 = time.perf_counter()
        size, back = ffv1_round_trip(image)
        row["encode_ms"]["ffv1"] = 1e3 * (time.perf_counter() - t0)  # encode + decode
        if not np.array_equal(back, image):
            raise RuntimeError(f"ffv1 did not round-trip {path}")
        row["bits"]["ffv1"] = 8 * size
        row["samples"] = samples
        rows.append(row)
        print(
            f"{row['image']}: "
            + ", ".join(f"{k} {v / pixels:.3f}" for k, v in row["bits"].items()),
            flush=True,
        )
    result = {
        "benchmark": "lossless",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "images": rows,
        "totals": totals(rows),
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(table(result))


def totals(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Per set: total bits per pixel of every codec, and our encode/decode M samples/s."""
    out: dict[str, Any] = {}
    for name in sorted({r["set"] for r in rows}):
        sel = [r for r in rows if r["set"] == name]
        pixels = sum(r["pixels"] for r in sel)
        samples = sum(r["samples"] for r in sel)
        codecs = list(sel[0]["bits"])
        out[name] = {
            "images": len(sel),
            "bpp": {c: round(sum(r["bits"][c] for r in sel) / pixels, 4) for c in codecs},
            "roi_bpp": round(
                sum(r["roi_bits"] for r in sel) / sum(r["roi_pixels"] for r in sel), 4
            ),
            "encode_msamples_s": {
                c: round(samples / (1e3 * sum(r["encode_ms"][c] for r in sel)), 2) for c in codecs
            },
            "decode_msamples_s": {
                c: round(samples / (1e3 * sum(r["decode_ms"][c] for r in sel)), 2)
                for c in codecs
                if all(c in r["decode_ms"] for r in sel)
            },
        }
    return out


def table(result: dict[str, Any]) -> str:
    """Markdown: total bpp per set and codec, then our speed."""
    tot = result["totals"]
    sets = [s for s in ("classic-gray", "other-gray", "synthetic", "washsat", "colour") if s in tot]
    codecs = list(tot[sets[0]]["bpp"])
    lines = [
        "| codec | "
        + " | ".join(f"{s} ({tot[s]['images']})" for s in sets)
        + " | enc / dec M samples/s (classic-gray, colour) |"
    ]
    lines.append("|---|" + "---:|" * (len(sets) + 1))
    for c in codecs:
        speed = []
        for s in ("classic-gray", "colour"):
            if s in tot:
                e = tot[s]["encode_msamples_s"].get(c)
                d = tot[s]["decode_msamples_s"].get(c)
                speed.append(f"{e:.1f} / {d:.1f}" if d is not None else f"{e:.1f} / -")
        lines.append(
            f"| {c} | "
            + " | ".join(f"{tot[s]['bpp'][c]:.3f}" for s in sets)
            + " | "
            + ", ".join(speed)
            + " |"
        )
    return "\n".join(lines)
