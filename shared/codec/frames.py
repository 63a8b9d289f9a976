"""Stored frames of a camera stream, decoded: the pure part shared by the file server
(``file_server.frames``) and the physician's offline viewer (``physician_client.download``).

The units of a camera stream are in coding order (= index order: the robot codes without B
pictures), so decoding frame ``K`` takes the units from the latest key unit at or before
``K`` up to ``K`` (:func:`decode_run`). The picture goes out as a one-frame y4m holding the
decoded planes exactly (:func:`to_y4m`), an RGB PNG (:func:`to_png`), and the exact-ROI
mask as a 0/255 PNG (:func:`mask_png`). Bytes and arrays in, bytes and arrays out; callers
run these off their event loop.
"""

from __future__ import annotations

from fractions import Fraction
from io import BytesIO

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.codec.composite import CompositeDecoder, planes_image
from shared.codec.errors import CodecError
from shared.codec.planes import Planes
from shared.codec.stream import composite_frame_number
from shared.errors import TelemedError
from shared.vision.y4m import Y4MHeader, write_frame, write_header


class FrameNotDecodable(TelemedError):
    """A stored frame cannot be decoded: a unit it depends on is missing or not a picture."""

    status = 409
    title = "Frame not decodable"
    slug = "not-decodable"


def frame_number(unit: bytes) -> int:
    """The coded picture number of a stored composite unit.

    Raises
    ------
    FrameNotDecodable
        The unit is not a composite picture.
    """
    try:
        return composite_frame_number(unit)
    except CodecError as exc:
        raise FrameNotDecodable(f"a stored unit is not a composite picture: {exc}") from exc


def check_run(units: list[bytes]) -> None:
    """Raise :class:`FrameNotDecodable` unless ``units`` are consecutive coded pictures."""
    numbers = [frame_number(u) for u in units]
    for a, b in zip(numbers, numbers[1:], strict=False):
        if b != a + 1:
            raise FrameNotDecodable(
                "a unit between the key unit and this frame was never stored "
                f"(coded picture {a + 1} is missing)"
            )


def decode_run(
    units: list[bytes], decoder: CompositeDecoder | None = None
) -> tuple[Planes, NDArray[np.bool_] | None]:
    """Decode ``units`` in order; the last picture and its exact-ROI mask.

    Parameters
    ----------
    units : list of bytes
        Consecutive coded pictures, a key unit first (unless ``decoder`` has decoded the
        unit before the first already).
    decoder : CompositeDecoder, optional
        A decoder to go on with (default: a fresh one).

    Raises
    ------
    FrameNotDecodable
        A unit is not a composite picture or one is missing between them.
    CodecError, MissingReference
        The codec's own refusals (a damaged unit, a reference never decoded).
    """
    if not units:
        raise FrameNotDecodable("no units to decode")
    check_run(units)
    dec = decoder or CompositeDecoder()
    for unit in units[:-1]:  # only their lossy layer feeds the next (the x264 layer)
        dec.decode(unit, exact=False)
    picture = dec.decode(units[-1])
    return picture.planes, picture.mask


def to_y4m(planes: Planes, fps: float = 30.0) -> bytes:
    """One-frame YUV4MPEG2 of 4:2:0 ``planes`` (``C420jpeg``, as :mod:`shared.vision.y4m`).

    Parameters
    ----------
    planes : list of ndarray
        Y, U, V (uint8; chroma half the luma size each way).
    fps : float, optional
        The stream's frame rate, written as a ratio.

    Returns
    -------
    bytes
        Header line, ``FRAME`` line and the planes, exactly.
    """
    h, w = planes[0].shape
    rate = Fraction(fps if fps > 0 else 30.0).limit_denominator(1001)
    header = Y4MHeader(w, h, (rate.numerator, rate.denominator), "p", (1, 1), "420jpeg")
    out = BytesIO()
    write_header(out, header)
    write_frame(out, header, [np.asarray(p, np.uint8) for p in planes])
    return out.getvalue()


#: How the PNGs are deflated: zlib level 1 with run-length matches writes a 720p frame in
#: ~28 ms where OpenCV's default (level 3) takes ~55, and smaller (~380 KB instead of ~460
#: for a 720p video frame), which the frame-at-time answer feels.
PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY,
              cv2.IMWRITE_PNG_STRATEGY_RLE]  # fmt: skip


def _png(image: NDArray[np.uint8]) -> bytes:
    ok, buf = cv2.imencode(".png", image, PNG_PARAMS)
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image as PNG
        raise ValueError("PNG encoding failed")
    return bytes(buf.tobytes())


def to_png(planes: Planes) -> bytes:
    """The picture as an RGB PNG (BT.601, as :func:`shared.codec.composite.planes_image`)."""
    rgb = planes_image(planes, rgb=True)
    return _png(np.ascontiguousarray(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)))


def mask_png(mask: NDArray[np.bool_]) -> bytes:
    """The exact-ROI mask as an 8-bit gray PNG: 255 inside the ROI, 0 elsewhere."""
    return _png(np.where(mask, 255, 0).astype(np.uint8))
