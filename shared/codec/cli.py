"""``telemed codec``: encode and decode images with the seed's lossless ROI coder."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import typer

app = typer.Typer(help="The seed's codecs (section 4).", no_args_is_help=True)


def _read_image(path: Path, what: str) -> Any:
    import cv2
    import numpy as np

    from shared.codec.lossless import CodecError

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

    from shared.codec.lossless import CodecError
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


@app.command()
def encode(
    src: Annotated[Path, typer.Argument(metavar="IN", help="PNG: 8-bit gray or RGB, 16-bit gray")],
    dst: Annotated[Path, typer.Argument(metavar="OUT", help="the bitstream to write")],
    lossless: Annotated[bool, typer.Option(help="the lossless ROI coder")] = False,
    roi_mask: Annotated[Path | None, typer.Option(help="ROI: nonzero pixels of a PNG")] = None,
    roi_rect: Annotated[str | None, typer.Option(help="ROI: X,Y,W,H")] = None,
    roi_polygon: Annotated[str | None, typer.Option(help="ROI: X,Y;X,Y;... vertices")] = None,
    predictor: Annotated[str, typer.Option(help="gap (default) or med")] = "gap",
    joint: Annotated[bool, typer.Option(help="the seed's joint coding of four symbols")] = False,
) -> None:
    """Encode an image; prints JSON with the sizes."""
    from shared.codec.lossless import CodecError, LosslessOptions
    from shared.codec.lossless import encode as encode_image

    if not lossless:
        raise CodecError("only --lossless is available: the lossy coder is not built yet")
    if predictor not in ("gap", "med"):
        raise CodecError(f"--predictor must be gap or med, not {predictor!r}")
    image = _read_image(src, "image")
    roi = _roi(image.shape[:2], roi_mask, roi_rect, roi_polygon)
    options = LosslessOptions(predictor=predictor, joint=joint)  # type: ignore[arg-type]
    data = encode_image(image, roi, options)
    tmp = dst.with_name(dst.name + ".part")
    tmp.write_bytes(data)
    tmp.replace(dst)
    pixels = image.shape[0] * image.shape[1]
    print(json.dumps({"bytes": len(data), "pixels": pixels, "bpp": 8 * len(data) / pixels}))


@app.command()
def decode(
    src: Annotated[Path, typer.Argument(metavar="IN", help="a bitstream from `encode`")],
    dst: Annotated[Path, typer.Argument(metavar="OUT", help="the image (PNG)")],
    mask_out: Annotated[Path | None, typer.Option(help="also write the ROI mask here")] = None,
) -> None:
    """Decode a bitstream; the pixels outside the ROI are 0."""
    import numpy as np

    from shared.codec.lossless import CodecError
    from shared.codec.lossless import decode as decode_stream

    if not src.is_file():
        raise CodecError(f"cannot read {src}: no such file")
    decoded = decode_stream(src.read_bytes())
    _write_image(dst, decoded.image)
    if mask_out is not None:
        _write_image(mask_out, decoded.mask.astype(np.uint8) * 255)
    h, w = decoded.mask.shape
    print(json.dumps({"width": w, "height": h, "roi_pixels": int(decoded.mask.sum())}))
