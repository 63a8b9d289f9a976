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
    if out.exists():  # the sections run on their own (``temporal``) are kept
        old = json.loads(out.read_text())
        result.update({k: v for k, v in old.items() if k == "temporal"})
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


# --- temporal (issue 17): the ROI of a video, intra-only vs temporal, beside FFV1 and x264


def centred_ellipse(shape: tuple[int, int], share: float = 0.25) -> np.ndarray:
    """A (H, W) bool ellipse centred in the frame, axes in the frame's aspect ratio,
    covering ``share`` of it."""
    h, w = shape
    b = np.sqrt(share * h * w / np.pi * h / w)
    a = b * w / h
    yy, xx = np.mgrid[:h, :w]
    return np.asarray(((xx - (w - 1) / 2) / a) ** 2 + ((yy - (h - 1) / 2) / b) ** 2 <= 1)


def sim_wound_clip(frames: int, margin: int = 24) -> tuple[list[np.ndarray], np.ndarray]:
    """Camera 1's luma (480 x 640) of the simulated visit (default patient: breathing 2 mm
    every 4 s, the simulator's sensor noise, 15 fps, laser off) and the wound ROI: the wound's
    mask at the start, dilated by ``margin`` pixels (the periwound skin), fixed."""
    from robot_client.sources import SimSource

    src = SimSource(visit_seconds=frames / 15.0, fps=15.0, realtime=False, supersample=1,
                    laser_every=10**6, seed=11)  # fmt: skip
    luma = [np.ascontiguousarray(src.frame(i)[0].planes[0]) for i in range(frames)]
    wound = src.wound_masks[0].astype(np.uint8)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * margin + 1, 2 * margin + 1))
    return luma, cv2.dilate(wound, kernel).astype(np.bool_)


def _video_bytes(
    frames: list[np.ndarray], codec: str, options: dict[str, str], check: bool = True
) -> tuple[int, float]:
    """(packets + codec header bytes, seconds to encode and decode) of gray ``frames`` in
    ``codec`` (PyAV, one thread), every frame decoded back and compared."""
    import io

    import av

    buf = io.BytesIO()
    size = 0
    t0 = time.perf_counter()
    with av.open(buf, "w", format="matroska") as container:
        stream: Any = container.add_stream(codec, rate=25)  # a video stream (codec by name)
        stream.width, stream.height, stream.pix_fmt = frames[0].shape[1], frames[0].shape[0], "gray"
        stream.codec_context.options = options
        stream.codec_context.thread_count = 1
        for f in frames:
            for packet in stream.encode(av.VideoFrame.from_ndarray(f, format="gray")):
                size += packet.size
                container.mux(packet)
        for packet in stream.encode(None):
            size += packet.size
            container.mux(packet)
        size += len(bytes(stream.codec_context.extradata or b""))
    buf.seek(0)
    with av.open(buf, "r") as container:
        back = [fr.to_ndarray(format="gray") for fr in container.decode(video=0)]
    if check and (len(back) != len(frames) or any(
        not np.array_equal(a, b) for a, b in zip(back, frames, strict=True)
    )):  # fmt: skip
        raise RuntimeError(f"{codec} did not round-trip")
    return size, time.perf_counter() - t0


def temporal_clip(
    name: str, frames: list[np.ndarray], mask: np.ndarray, key_interval: int
) -> dict[str, Any]:
    """One ROI: our coder intra-only and temporal (bytes, M ROI samples/s), FFV1 and
    libx264 lossless on the ROI (outside set to 128; FFV1 also on the ROI's bounding box)."""
    from shared.codec.temporal import decode_sequence, encode_sequence

    samples = int(mask.sum()) * len(frames)
    row: dict[str, Any] = {
        "clip": name,
        "frames": len(frames),
        "size": list(frames[0].shape),
        "roi_pixels": int(mask.sum()),
        "key_interval": key_interval,
        "bytes": {},
        "encode_msamples_s": {},
        "decode_msamples_s": {},
    }
    for label, interval in (("intra", 1), ("temporal", key_interval)):
        t0 = time.perf_counter()
        units = encode_sequence(frames, mask, interval)
        t1 = time.perf_counter()
        back = decode_sequence(units)
        t2 = time.perf_counter()
        if any(not np.array_equal(b[mask], f[mask]) for b, f in zip(back, frames, strict=True)):
            raise RuntimeError(f"{label} is not lossless on {name}")
        row["bytes"][label] = sum(map(len, units))
        row["encode_msamples_s"][label] = round(samples / (t1 - t0) / 1e6, 2)
        row["decode_msamples_s"][label] = round(samples / (t2 - t1) / 1e6, 2)
        if label == "temporal":
            row["key_units"] = sum(1 for u in units if u[5] == 0)
    masked = [np.where(mask, f, 128).astype(np.uint8) for f in frames]
    ys, xs = np.nonzero(mask)
    box = [
        np.ascontiguousarray(f[ys.min() : ys.max() + 1, xs.min() : xs.max() + 1]) for f in frames
    ]
    # FFV1 at its best: range coder with large contexts, one key frame (its states carried).
    ffv1 = {"level": "3", "coder": "1", "context": "1", "g": str(len(frames)), "slices": "4"}
    for label, clip in (("ffv1", masked), ("ffv1-box", box)):
        size, secs = _video_bytes(clip, "ffv1", ffv1)
        row["bytes"][label] = size
        row["encode_msamples_s"][label + " (enc+dec)"] = round(samples / secs / 1e6, 2)
    x264 = {"qp": "0", "preset": "medium", "g": str(key_interval)}
    size, secs = _video_bytes(masked, "libx264", x264, check=False)
    row["bytes"]["x264-qp0"] = size
    row["encode_msamples_s"]["x264-qp0 (enc+dec)"] = round(samples / secs / 1e6, 2)
    b = row["bytes"]
    row["temporal_vs_intra"] = round(b["temporal"] / b["intra"] - 1, 4)
    row["temporal_vs_ffv1"] = round(b["temporal"] / min(b["ffv1"], b["ffv1-box"]) - 1, 4)
    row["temporal_vs_x264"] = round(b["temporal"] / b["x264-qp0"] - 1, 4)
    return row


def run_temporal(
    clips: list[Path], frames: int, key_interval: int, out: Path, sim_frames: int = 30
) -> dict[str, Any]:
    """The ``temporal`` section: each clip's first ``frames`` frames under the centred 25 %
    ellipse, and ``sim_frames`` of the simulated visit's wound ROI; written into ``out``
    under ``temporal`` (its other keys kept)."""
    from shared.codec.temporal import decode_sequence, encode_sequence
    from shared.vision.video import read_luma

    warm = [np.zeros((32, 32), np.uint8)] * 3
    decode_sequence(encode_sequence(warm, np.ones((32, 32), np.bool_), 2))  # compile first
    rows = []
    for path in clips:
        luma = [np.ascontiguousarray(f) for f in read_luma(path, frames)]
        rows.append(temporal_clip(path.name, luma, centred_ellipse(luma[0].shape), key_interval))
        print(json.dumps(rows[-1]), flush=True)
    if sim_frames:
        luma, wound = sim_wound_clip(sim_frames)
        rows.append(temporal_clip("sim-visit wound", luma, wound, key_interval))
        print(json.dumps(rows[-1]), flush=True)
    result = {
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "anchors": "FFV1 level 3, range coder, large contexts, one key frame, 4 slices, on "
        "the frames with the outside set to 128 (ffv1) and on the ROI's bounding box "
        "(ffv1-box); libx264 qp 0 preset medium, GOP = key interval, outside 128; PyAV, "
        "one thread",
        "clips": rows,
    }
    existing = json.loads(out.read_text()) if out.exists() else {}
    existing["temporal"] = result
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(existing, indent=2) + "\n")
    print(temporal_table(result))
    return result


def temporal_table(result: dict[str, Any]) -> str:
    """Markdown: per clip our intra-only and temporal bytes, the anchors, the speeds."""
    lines = [
        "| ROI (frames, ROI px) | intra-only | temporal | vs intra | FFV1 (masked / box) "
        "| vs FFV1 | x264 qp 0 | vs x264 | enc / dec M samples/s (intra; temporal) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in result["clips"]:
        b, e, d = r["bytes"], r["encode_msamples_s"], r["decode_msamples_s"]
        lines.append(
            f"| {r['clip']} ({r['frames']}, {r['roi_pixels']}) | {b['intra']} | {b['temporal']} "
            f"| {100 * r['temporal_vs_intra']:+.1f} % | {b['ffv1']} / {b['ffv1-box']} "
            f"| {100 * r['temporal_vs_ffv1']:+.1f} % | {b['x264-qp0']} "
            f"| {100 * r['temporal_vs_x264']:+.1f} % "
            f"| {e['intra']:.1f} / {d['intra']:.1f}; {e['temporal']:.1f} / {d['temporal']:.1f} |"
        )
    return "\n".join(lines)
