"""The composite ROI frame (section 4): the lossless ROI layer + a lossy layer for the rest.

One composite unit per picture. The ROI (the wound) is coded exactly by the seed's lossless
coder (:func:`shared.codec.lossless.encode_masked`, per 4:2:0 plane: luma under the mask,
chroma where any of its 2x2 luma is in it); the rest by the lossy layer: the seed's coder
(:mod:`shared.codec.lossy`), whose macroblocks wholly inside the ROI are not coded at all
and whose references hold the exact ROI samples, or libx264 (live streaming at low CPU),
whose ROI macroblocks are flattened to grey so they cost next to nothing. The decoder puts
the exact samples over the lossy picture: the ROI is bit-exact whatever the lossy layer.
Both lossy layers stand behind one protocol (:mod:`shared.codec.layers`).

Layout (big-endian)::

    magic "TC" | version u8 | codec u8 (0 seed, 1 x264) | frame u32 | flags u8
    | mask frame u32 (0xFFFFFFFF: no ROI) | width u16 | height u16
    [flags bit 0: the ROI mask: length u32 + bitmap coded as by the lossless coder]
    lossless layer: length u32 + bytes | lossy layer: length u32 + bytes | crc32 u32

A mask travels with every key unit and whenever it changes; other units name the unit that
carried theirs, so a lost unit is detected (:class:`~shared.codec.lossy.MissingReference`)
and decoding recovers at the next key unit.
"""

from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.codec import lossless, masks
from shared.codec.errors import CodecError
from shared.codec.layers import (
    CODECS,
    Codec,
    LayerUnit,
    LossyLayer,
    LossyLayerDecoder,
    layer_decoder,
    open_layer,
)
from shared.codec.lossy import OVERRUN_SLACK, MissingReference, Overlay, Planes, chroma_mask
from shared.codec.planes import check_planes
from shared.codec.rangecoder import min_bytes_read, new_decoder, new_model
from shared.codec.x264 import split_i420

__all__ = [
    "CODECS",
    "Codec",
    "CompositeDecoder",
    "CompositeEncoder",
    "CompositeFrame",
    "CompositeUnit",
    "decode_image",
    "encode_image",
    "image_planes",
    "masks_of",
    "planes_image",
]

MAGIC = b"TC"
VERSION = 1
NO_MASK = 0xFFFFFFFF
FLAG_MASK, FLAG_KEY = 1, 2
_HEAD = struct.Struct(">2sBBIBIHH")


@dataclass(frozen=True)
class CompositeUnit:
    """One coded picture: its bytes, the size of each layer, the encoder's reconstruction
    (``None`` for x264, whose reconstruction stays inside libx264)."""

    data: bytes
    frame: int
    key: bool
    lossless_bytes: int
    lossy_bytes: int
    planes: Planes | None


@dataclass(frozen=True)
class CompositeFrame:
    """A decoded picture (display number ``frame``) and its ROI mask (luma, or None)."""

    frame: int
    planes: Planes
    mask: NDArray[np.bool_] | None


Masks = tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]


def masks_of(mask: NDArray[np.bool_]) -> Masks:
    c = chroma_mask(mask)
    return (mask, c, c)


def _code_mask(mask: NDArray[np.bool_]) -> bytes:
    return lossless.mask_bytes(mask)


def _decode_mask(data: bytes, h: int, w: int) -> NDArray[np.bool_]:
    floor = min_bytes_read(h * w, masks.MASK_CONTEXTS) - OVERRUN_SLACK  # a decision per pixel
    if len(data) < floor:
        raise CodecError(
            f"truncated composite unit: the ROI mask of a {w}x{h} picture needs at least "
            f"{floor} bytes, it has {len(data)}"
        )
    coded = np.frombuffer(data, np.uint8).copy()
    st = new_decoder(coded)
    bitmap = np.zeros((h, w), np.uint8)
    masks.code_mask(bitmap, True, st, coded, new_model(masks.MASK_CONTEXTS), masks.template())
    if st[3] > OVERRUN_SLACK:
        raise CodecError("corrupt composite unit: the ROI mask is cut short")
    return bitmap.astype(np.bool_)


@dataclass
class _Roi:
    """What an encoder derives from one ROI mask, kept while the mask stays the same: the
    planes' masks (the same tuple, so a lossy layer may key its own derivations on it) and
    the coded mask."""

    mask: NDArray[np.bool_]
    masks: Masks
    coded: bytes | None = None


class CompositeEncoder:
    """Encode 4:2:0 pictures with an optional ROI mask into composite units (coding order).

    Parameters
    ----------
    width, height : int
        Picture size (even).
    codec : "seed" or "x264"
        The lossy layer.
    qp, gop : int
        Lossy QP and longest GOP.
    bitrate, fps : float
        Target bit/s of the lossy layer (``None``: constant QP) and the frame rate.
    preset : str
        The x264 preset (x264 layer only).
    """

    def __init__(
        self, width: int, height: int, codec: Codec = "seed", qp: int = 27, gop: int = 50,
        bitrate: float | None = None, fps: float = 30.0, preset: str = "veryfast",
        bframes: int = 2,
    ) -> None:  # fmt: skip
        self.width, self.height, self.codec = width, height, codec
        #: the lossy layer (the seed's coder or libx264: :mod:`shared.codec.layers`)
        self.layer: LossyLayer = open_layer(
            codec, width, height, qp=qp, gop=gop, bframes=bframes, bitrate=bitrate, fps=fps,
            preset=preset,
        )  # fmt: skip
        self._waiting: dict[int, tuple[Planes, NDArray[np.bool_] | None]] = {}
        self._frame = 0
        self._sent: NDArray[np.bool_] | None = None
        self._sent_frame = NO_MASK
        self._roi: _Roi | None = None

    def _roi_of(self, mask: NDArray[np.bool_]) -> _Roi:
        """The derived masks of ``mask`` (computed again only when the mask changes)."""
        roi = self._roi
        if roi is None or not np.array_equal(roi.mask, mask):
            roi = self._roi = _Roi(mask.copy(), masks_of(mask))
        return roi

    def request_key(self) -> None:
        """Make the next unit a key unit (a receiver lost one)."""
        self.layer.request_key()

    def encode(self, planes: Planes, mask: NDArray[np.bool_] | None = None) -> list[CompositeUnit]:
        """Take the next picture and its ROI (luma-sized bool mask, or None)."""
        h, w = self.height, self.width
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (h, w) or mask.dtype != np.bool_:
                raise CodecError(f"the ROI mask must be a ({h}, {w}) bool array")
            if not mask.any():
                mask = None
        check_planes(planes, w, h)
        overlay = Overlay(self._roi_of(mask).masks, planes) if mask is not None else None
        frame = self._frame
        self._waiting[frame] = (planes, mask)
        try:
            units = self.layer.encode(planes, overlay)
        except BaseException:
            del self._waiting[frame]
            raise
        self._frame += 1
        return [self._wrap(u) for u in units]

    def flush(self) -> list[CompositeUnit]:
        """The units of the pictures still waiting (the seed coder's B pictures)."""
        return [self._wrap(u) for u in self.layer.flush()]

    def _wrap(self, unit: LayerUnit) -> CompositeUnit:
        frame, key, lossy, rec = unit
        planes, mask = self._waiting.pop(frame)
        flags = FLAG_KEY if key else 0
        mask_bytes = b""
        if mask is None:
            mask_frame = NO_MASK
            if key:  # a decoder may start here: no later unit may lean on an earlier mask
                self._sent = None
        else:
            roi = self._roi_of(mask)
            if key or self._sent is None or not np.array_equal(mask, self._sent):
                flags |= FLAG_MASK
                if roi.coded is None:
                    roi.coded = _code_mask(roi.mask)
                coded = roi.coded
                mask_bytes = struct.pack(">I", len(coded)) + coded
                self._sent, self._sent_frame = mask, frame
            mask_frame = self._sent_frame
        layer = (
            lossless.encode_masked(planes, list(self._roi_of(mask).masks))
            if mask is not None
            else b""
        )
        head = _HEAD.pack(
            MAGIC, VERSION, CODECS[self.codec], frame, flags, mask_frame, self.width, self.height
        )
        body = (
            head
            + mask_bytes
            + struct.pack(">I", len(layer))
            + layer
            + struct.pack(">I", len(lossy))
            + lossy
        )
        data = body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
        return CompositeUnit(data, frame, key, len(layer) + len(mask_bytes), len(lossy), rec)


class CompositeDecoder:
    """Decode composite units in coding order."""

    def __init__(self) -> None:
        self._layers: dict[int, LossyLayerDecoder] = {}  # codec byte -> its decoder
        self._mask: NDArray[np.bool_] | None = None
        self._mask_raw: bytes | None = None  # the coded mask, until it is needed
        self._mask_frame = NO_MASK
        self._shape: tuple[int, int] | None = None

    def _current_mask(self, h: int, w: int) -> NDArray[np.bool_]:
        if self._mask is None and self._mask_raw is not None:
            self._mask = _decode_mask(self._mask_raw, h, w)
        assert self._mask is not None
        return self._mask

    def decode(self, data: bytes, exact: bool = True) -> CompositeFrame:
        """Decode one unit.

        ``exact=False`` skips what later units do not depend on: with the x264 layer, the
        lossless ROI layer (and the mask, decoded only once a unit needs it) and the copy
        of the picture out of the decoder, so ``planes`` comes back empty and ``mask``
        ``None``. Use it for the units
        before the one wanted (decoding from a key unit to a frame); the seed layer's
        references hold the exact samples, so there it decodes in full anyway.

        Raises
        ------
        CodecError
            A damaged unit (the decoder's state is unchanged by it).
        MissingReference
            The unit needs a picture or a mask this decoder did not get.
        """
        if not isinstance(data, bytes | bytearray | memoryview):
            raise CodecError("a composite unit must be bytes")
        data = bytes(data)
        if len(data) < _HEAD.size + 12:
            raise CodecError(f"truncated composite unit: {len(data)} bytes")
        magic, version, codec, frame, flags, mask_frame, w, h = _HEAD.unpack_from(data)
        if magic != MAGIC:
            raise CodecError("not a telemed composite unit (bad magic)")
        if version != VERSION:
            raise CodecError(
                f"composite unit version {version} is not supported (this decoder reads {VERSION})"
            )
        if codec not in CODECS.values():
            raise CodecError(f"unknown lossy layer codec {codec}")
        if flags & ~(FLAG_MASK | FLAG_KEY):
            raise CodecError(f"unknown composite unit flags 0x{flags:02x}")
        if not (2 <= w <= 8192 and 2 <= h <= 8192) or w % 2 or h % 2:
            raise CodecError(f"picture size {w}x{h} is not even or outside 2..8192")
        (crc,) = struct.unpack_from(">I", data, len(data) - 4)
        if zlib.crc32(data[:-4]) & 0xFFFFFFFF != crc:
            raise CodecError("corrupt composite unit: checksum mismatch (damaged or truncated)")
        layer_dec = self._layers.get(codec)
        if layer_dec is None:
            layer_dec = self._layers[codec] = layer_decoder(codec)
        rd = lossless.Reader(data[:-4])
        rd.pos = _HEAD.size
        skip = not exact and not layer_dec.needs_overlay
        mask: NDArray[np.bool_] | None = None
        raw: bytes | None = None
        if flags & FLAG_MASK:
            (n,) = rd.unpack(">I", "the ROI mask length")
            raw = rd.take(n, "the ROI mask")
            if mask_frame != frame:
                raise CodecError("corrupt composite unit: a mask carried by another unit")
            if not skip:
                mask = _decode_mask(raw, h, w)
        elif mask_frame != NO_MASK:
            held = self._mask if self._mask is not None else self._mask_raw
            if mask_frame != self._mask_frame or held is None or self._shape != (h, w):
                raise MissingReference(f"the ROI mask of picture {mask_frame} was not received")
            if not skip:
                mask = self._current_mask(h, w)
        (n,) = rd.unpack(">I", "the lossless layer length")
        layer = rd.take(n, "the lossless layer")
        (n,) = rd.unpack(">I", "the lossy layer length")
        lossy = rd.take(n, "the lossy layer")
        if rd.pos != len(rd.data):
            raise CodecError("corrupt composite unit: bytes after the lossy layer")
        overlay = None
        if skip:
            if layer and mask_frame == NO_MASK:
                raise CodecError("corrupt composite unit: a lossless layer without a mask")
        elif mask is not None:
            ms = masks_of(mask)
            samples = lossless.decode_masked(layer, list(ms))
            overlay = Overlay(ms, samples)
        elif layer:
            raise CodecError("corrupt composite unit: a lossless layer without a mask")
        planes = layer_dec.decode(lossy, frame, w, h, overlay, picture=not skip)
        if flags & FLAG_MASK:
            self._mask, self._mask_raw, self._mask_frame = mask, raw, frame
            self._shape = (h, w)
        return CompositeFrame(frame, planes, mask)


# ------------------------------------------------------------------------------ images


def image_planes(image: NDArray[np.uint8]) -> Planes:
    """4:2:0 planes of an even-sized gray (H, W) or RGB (H, W, 3) image (BT.601, OpenCV)."""
    h, w = image.shape[:2]
    if image.ndim == 2:
        c = np.full((h // 2, w // 2), 128, np.uint8)
        return [np.ascontiguousarray(image), c, c.copy()]
    yuv = np.asarray(cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2YUV_I420), np.uint8)
    return split_i420(yuv, h, w)


def planes_image(planes: Planes, rgb: bool) -> NDArray[np.uint8]:
    """Inverse of :func:`image_planes` (lossy: chroma is subsampled)."""
    if not rgb:
        return planes[0].copy()
    h, w = planes[0].shape
    yuv = np.concatenate([p.ravel() for p in planes]).reshape(h * 3 // 2, w)
    return np.ascontiguousarray(cv2.cvtColor(yuv, cv2.COLOR_YUV2RGB_I420))


_IMG = struct.Struct(">2sBBBHH")  # magic "TI", version, colour (0 gray, 1 rgb), codec, w, h


def encode_image(
    image: NDArray[np.uint8], qp: int, mask: NDArray[np.bool_] | None = None, codec: Codec = "seed"
) -> bytes:
    """Code a still image: lossy everywhere, exact (the lossless coder, RGB) under ``mask``.

    Layout: magic "TI" | version u8 | colour u8 | codec u8 | width u16 | height u16 |
    lossless image stream (length u32 + bytes; 0 without ROI) | lossy unit (length u32 + bytes).
    """
    if image.dtype != np.uint8 or not (
        image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 3)
    ):
        raise CodecError("lossy coding takes 8-bit gray or RGB images")
    h, w = image.shape[:2]
    if not (1 <= h <= 8192 and 1 <= w <= 8192):
        raise CodecError(f"image {w}x{h} is outside 1..8192 per side")
    if mask is not None and (mask.shape != (h, w) or not mask.any()):
        raise CodecError(f"the ROI mask must be a non-empty ({h}, {w}) mask")
    even = np.asarray(_even(image), np.uint8)
    planes = image_planes(even)
    exact = b""
    overlay = None
    if mask is not None:
        exact = lossless.encode(image, mask)
        overlay = _image_overlay(even, np.asarray(_even(mask), np.bool_))
    eh, ew = even.shape[:2]
    layer = open_layer(codec, ew, eh, qp=qp, gop=1, bframes=0, preset="medium")
    layer.request_key()
    lossy = layer.encode(planes, overlay)[0].data
    head = _IMG.pack(b"TI", VERSION, 1 if image.ndim == 3 else 0, CODECS[codec], w, h)
    return head + struct.pack(">I", len(exact)) + exact + struct.pack(">I", len(lossy)) + lossy


def decode_image(data: bytes) -> tuple[NDArray[np.uint8], NDArray[np.bool_] | None]:
    """Inverse of :func:`encode_image`: (image, ROI mask or None)."""
    rd = lossless.Reader(bytes(data))
    magic, version, colour, codec, w, h = _IMG.unpack(rd.take(_IMG.size, "the image header"))
    if magic != b"TI":
        raise CodecError("not a telemed lossy image (bad magic)")
    if version != VERSION or colour > 1 or codec not in CODECS.values():
        raise CodecError("unsupported lossy image version, colour mode or codec")
    (n,) = rd.unpack(">I", "the lossless layer length")
    exact_data = rd.take(n, "the lossless layer")
    (n,) = rd.unpack(">I", "the lossy layer length")
    lossy = rd.take(n, "the lossy layer")
    if rd.pos != len(rd.data):
        raise CodecError("corrupt image: bytes after the lossy layer")
    exact = mask = overlay = None
    if exact_data:
        dec = lossless.decode(exact_data)
        exact, mask = dec.image, dec.mask
        if (
            exact.shape[:2] != (h, w)
            or exact.dtype != np.uint8
            or (exact.ndim == 3) != bool(colour)
        ):
            raise CodecError("corrupt image: the layers disagree on the image")
        overlay = _image_overlay(
            np.asarray(_even(exact), np.uint8), np.asarray(_even(mask), np.bool_)
        )
    eh, ew = h + h % 2, w + w % 2
    try:  # the exact pixels go over the picture below, the overlay's samples among them
        planes = layer_decoder(codec).decode(lossy, 0, ew, eh, overlay)
    except MissingReference as e:  # a still image has no other picture to lean on
        raise CodecError(f"corrupt image: the lossy layer does not decode ({e})") from None
    if planes[0].shape != (eh, ew):
        raise CodecError("corrupt image: the lossy layer has another size")
    out = planes_image(planes, bool(colour))[:h, :w]
    if exact is not None and mask is not None:
        out[mask] = exact[mask]
    return out, mask


def _even(a: NDArray[np.generic]) -> NDArray[np.generic]:
    h, w = a.shape[:2]
    pad = [(0, h % 2), (0, w % 2)] + ([(0, 0)] if a.ndim == 3 else [])
    return np.pad(a, pad, mode="edge") if (h % 2 or w % 2) else a


def _image_overlay(image: NDArray[np.uint8], mask: NDArray[np.bool_]) -> Overlay:
    """Exact 4:2:0 samples both sides derive from the exact ROI pixels alone: luma under the
    mask, chroma where all four of its pixels are in it."""
    only = np.where(mask[..., None] if image.ndim == 3 else mask, image, 0).astype(np.uint8)
    planes = image_planes(only)
    h, w = mask.shape
    c = np.asarray(mask.reshape(h // 2, 2, w // 2, 2).all(axis=(1, 3)), np.bool_)
    return Overlay((mask, c, c.copy()), planes)
