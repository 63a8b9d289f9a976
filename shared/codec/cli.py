"""``telemed codec``: encode and decode images and videos with the seed's coders (lossless
ROI layer, lossy layer: the seed's or libx264), and export a visit to MP4 or Matroska."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

app = typer.Typer(help="The seed's codecs (section 4).", no_args_is_help=True)


def _read_image(path: Path, what: str) -> Any:
    import cv2
    import numpy as np

    from shared.codec.errors import CodecError

    data = np.fromfile(str(path), dtype=np.uint8) if path.is_file() else None
    if data is None:
        raise CodecError(f"cannot read {what} {path}: no such file")
    image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if image is None:
        raise CodecError(f"cannot decode {what} {path}: not a supported image format")
    if image.ndim == 3 and image.shape[2] == 4:
        raise CodecError(f"{path} has an alpha channel: give 8-bit gray, 16-bit gray or RGB")
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return np.ascontiguousarray(image)


def _write_image(path: Path, image: Any) -> None:
    import cv2

    out = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if image.ndim == 3 else image
    ok, data = cv2.imencode(path.suffix or ".png", out)
    if not ok:
        raise OSError(f"cannot write {path}: unsupported image format {path.suffix!r}")
    tmp = path.with_name(path.name + ".part")
    tmp.write_bytes(data.tobytes())
    tmp.replace(path)


def _roi(
    shape: tuple[int, int], mask_path: Path | None, rect: str | None, polygon: str | None
) -> Any:
    import numpy as np

    from shared.codec.errors import CodecError
    from shared.codec.masks import polygon_mask

    given = [v is not None for v in (mask_path, rect, polygon)]
    if sum(given) > 1:
        raise CodecError("give one of --roi-mask, --roi-rect, --roi-polygon")
    if mask_path is not None:
        mask = _read_image(mask_path, "ROI mask")
        if mask.ndim != 2 or mask.shape != shape:
            raise CodecError(f"ROI mask {mask_path} must be gray and {shape[1]}x{shape[0]}")
        return np.asarray(mask > 0)
    try:
        if rect is not None:
            x, y, w, h = (int(v) for v in rect.split(","))
            return (x, y, w, h)
        if polygon is not None:
            points = [tuple(float(v) for v in p.split(",")) for p in polygon.split(";")]
            if len(points) < 3 or any(len(p) != 2 for p in points):
                raise ValueError
            return polygon_mask(shape, points)  # type: ignore[arg-type]
    except ValueError:
        raise CodecError("--roi-rect is X,Y,W,H; --roi-polygon is X,Y;X,Y;X,Y...") from None
    return None


VIDEO_SUFFIXES = {".y4m", ".avi", ".mp4", ".mkv", ".mov"}


def _write_bytes(dst: Path, data: bytes) -> None:
    tmp = dst.with_name(dst.name + ".part")
    tmp.write_bytes(data)
    tmp.replace(dst)


@app.command()
def encode(
    src: Annotated[
        Path,
        typer.Argument(metavar="IN", help="PNG (8-bit gray or RGB, 16-bit gray) or .y4m video"),
    ],
    dst: Annotated[Path, typer.Argument(metavar="OUT", help="the bitstream to write")],
    lossless: Annotated[bool, typer.Option(help="the lossless ROI coder (images)")] = False,
    qp: Annotated[int, typer.Option(help="lossy QP, 0..51")] = 27,
    codec: Annotated[
        str, typer.Option(help="lossy layer: seed (the seed's coder) or x264")
    ] = "seed",
    gop: Annotated[int, typer.Option(help="longest GOP, pictures")] = 50,
    bitrate: Annotated[
        float | None, typer.Option(help="target bit/s (video; default constant QP)")
    ] = None,
    roi_mask: Annotated[Path | None, typer.Option(help="ROI: nonzero pixels of a PNG")] = None,
    roi_rect: Annotated[str | None, typer.Option(help="ROI: X,Y,W,H")] = None,
    roi_polygon: Annotated[str | None, typer.Option(help="ROI: X,Y;X,Y;... vertices")] = None,
    predictor: Annotated[str, typer.Option(help="lossless: gap (default) or med")] = "gap",
    joint: Annotated[bool, typer.Option(help="lossless: the seed's joint coding of four")] = False,
) -> None:
    """Encode an image or a video; prints JSON with the sizes.

    With an ROI the pixels inside it are exact (the lossless layer) and the rest lossy.
    """
    from shared.codec.errors import CodecError
    from shared.codec.lossless import LosslessOptions
    from shared.codec.lossless import encode as encode_image

    if codec not in ("seed", "x264"):
        raise CodecError(f"--codec must be seed or x264, not {codec!r}")
    if not 0 <= qp <= 51:
        raise CodecError(f"--qp must be within 0..51, not {qp}")
    if src.suffix.lower() in VIDEO_SUFFIXES:
        if lossless:
            raise CodecError("--lossless codes images; a video's exact part is its --roi-mask")
        _encode_video(src, dst, qp, codec, gop, bitrate, roi_mask, roi_rect, roi_polygon)
        return
    if predictor not in ("gap", "med"):
        raise CodecError(f"--predictor must be gap or med, not {predictor!r}")
    image = _read_image(src, "image")
    roi = _roi(image.shape[:2], roi_mask, roi_rect, roi_polygon)
    if lossless:
        options = LosslessOptions(predictor=predictor, joint=joint)  # type: ignore[arg-type]
        data = encode_image(image, roi, options)
    else:
        import numpy as np

        from shared.codec.composite import encode_image as encode_lossy
        from shared.codec.masks import rectangle_mask

        if image.dtype != np.uint8:
            raise CodecError("lossy coding takes 8-bit images; use --lossless for 16-bit")
        if isinstance(roi, tuple):
            roi = rectangle_mask(image.shape[:2], *roi)
        data = encode_lossy(image, qp, roi, codec)  # type: ignore[arg-type]
    _write_bytes(dst, data)
    pixels = image.shape[0] * image.shape[1]
    print(json.dumps({"bytes": len(data), "pixels": pixels, "bpp": 8 * len(data) / pixels}))


def _encode_video(
    src: Path, dst: Path, qp: int, codec: str, gop: int, bitrate: float | None,
    roi_mask: Path | None, roi_rect: str | None, roi_polygon: str | None,
) -> None:  # fmt: skip
    import numpy as np

    from shared.codec import container
    from shared.codec.composite import CompositeEncoder
    from shared.codec.errors import CodecError
    from shared.codec.masks import rectangle_mask
    from shared.vision.video import open_video

    with open_video(src) as (header, frames):
        if header.colourspace.startswith(("444", "422", "mono")):
            raise CodecError(f"{src}: the coder takes 4:2:0 video, not C{header.colourspace}")
        w, h = header.width, header.height
        if w % 2 or h % 2:
            raise CodecError(f"{src}: the picture size {w}x{h} must be even")
        roi = _roi((h, w), roi_mask, roi_rect, roi_polygon)
        if isinstance(roi, tuple):
            roi = rectangle_mask((h, w), *roi)
        fps = header.rate[0] / header.rate[1]
        enc = CompositeEncoder(w, h, codec, qp, gop, bitrate, fps)  # type: ignore[arg-type]
        tmp = dst.with_name(dst.name + ".part")
        n = lossless_bytes = lossy_bytes = 0
        with tmp.open("wb") as out:
            container.write_header(out, container.StreamInfo(codec, w, h, header.rate))
            for planes in frames:
                for unit in enc.encode(planes, roi):
                    container.write_unit(out, unit.data)
                    lossless_bytes += unit.lossless_bytes
                    lossy_bytes += unit.lossy_bytes
                n += 1
            for unit in enc.flush():
                container.write_unit(out, unit.data)
                lossless_bytes += unit.lossless_bytes
                lossy_bytes += unit.lossy_bytes
        if n == 0:
            tmp.unlink()
            raise CodecError(f"{src} holds no frames")
        tmp.replace(dst)
    size = dst.stat().st_size
    print(
        json.dumps(
            {
                "frames": n,
                "bytes": size,
                "kbps": round(8 * size * fps / n / 1000, 3),
                "lossless_bytes": lossless_bytes,
                "lossy_bytes": lossy_bytes,
                "roi_pixels": int(np.asarray(roi).sum()) if roi is not None else 0,
            }
        )
    )


@app.command()
def decode(
    src: Annotated[Path, typer.Argument(metavar="IN", help="a bitstream from `encode`")],
    dst: Annotated[Path, typer.Argument(metavar="OUT", help="the image (PNG) or video (.y4m)")],
    mask_out: Annotated[
        Path | None, typer.Option(help="also write the ROI mask here (images)")
    ] = None,
) -> None:
    """Decode a bitstream. Lossless images: the pixels outside the ROI are 0. Videos: a
    picture that cannot be decoded repeats the last good one (counted in the JSON)."""
    import numpy as np

    from shared.codec.errors import CodecError
    from shared.codec.lossless import decode as decode_stream

    if not src.is_file():
        raise CodecError(f"cannot read {src}: no such file")
    data = src.read_bytes()
    if data[:4] == b"TMVS":
        _decode_video(src, dst)
        return
    if data[:2] == b"TI":
        from shared.codec.composite import decode_image

        image, mask = decode_image(data)
        _write_image(dst, image)
        if mask_out is not None and mask is not None:
            _write_image(mask_out, mask.astype(np.uint8) * 255)
        h, w = image.shape[:2]
        print(
            json.dumps(
                {"width": w, "height": h, "roi_pixels": int(mask.sum()) if mask is not None else 0}
            )
        )
        return
    decoded = decode_stream(data)
    _write_image(dst, decoded.image)
    if mask_out is not None:
        _write_image(mask_out, decoded.mask.astype(np.uint8) * 255)
    h, w = decoded.mask.shape
    print(json.dumps({"width": w, "height": h, "roi_pixels": int(decoded.mask.sum())}))


def _decode_video(src: Path, dst: Path) -> None:
    from shared.codec import container
    from shared.codec.errors import CodecError
    from shared.vision import y4m

    if dst.suffix.lower() != ".y4m":
        raise CodecError(
            f"a video decodes to .y4m, not {dst.suffix!r} (see `telemed codec export`)"
        )
    info, pictures, report = container.decode_file(src)
    header = y4m.Y4MHeader(info.width, info.height, info.rate, "p", (1, 1), "420jpeg")
    tmp = dst.with_name(dst.name + ".part")
    with tmp.open("wb") as out:
        y4m.write_header(out, header)
        for planes in pictures:
            y4m.write_frame(out, header, planes)
    tmp.replace(dst)
    print(json.dumps({"width": info.width, "height": info.height, "frames": report.frames,
                      "errors": report.errors, "concealed": report.concealed}))  # fmt: skip


@app.command()
def export(
    src: Annotated[
        Path, typer.Argument(metavar="IN", help="a video bitstream (.tmv) from `encode`")
    ],
    dst: Annotated[Path, typer.Argument(metavar="OUT", help="the .mp4 or .mkv to write")],
    crf: Annotated[int, typer.Option(help="x264 constant quality of the export")] = 18,
) -> None:
    """Export a visit's video to MP4 or Matroska (H.264 High, yuv420p) for any player."""
    from shared.codec import container
    from shared.codec.errors import CodecError

    if not src.is_file():
        raise CodecError(f"cannot read {src}: no such file")
    if not 0 <= crf <= 51:
        raise CodecError(f"--crf must be within 0..51, not {crf}")
    info, pictures, report = container.decode_file(src)
    size = container.export(pictures, info.rate, dst, crf)
    print(json.dumps({"frames": len(pictures), "bytes": size, "errors": report.errors}))
