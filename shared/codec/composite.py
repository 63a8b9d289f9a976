"""The composite ROI frame (section 4): the lossless ROI layer + a lossy layer for the rest.

One composite unit per picture. The ROI (the wound) is coded exactly by the seed's lossless
coder (:func:`shared.codec.lossless.encode_masked`, per 4:2:0 plane: luma under the mask,
chroma where any of its 2x2 luma is in it); the rest by the lossy layer: the seed's coder
(:mod:`shared.codec.lossy`), whose macroblocks wholly inside the ROI are not coded at all
and whose references hold the exact ROI samples, or libx264 (live streaming at low CPU),
whose ROI macroblocks are flattened to grey so they cost next to nothing. The decoder puts
the exact samples over the lossy picture: the ROI is bit-exact whatever the lossy layer.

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
from typing import TYPE_CHECKING, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.codec import lossless, masks
from shared.codec.errors import CodecError
from shared.codec.lossy import (
    KIND_I,
    OVERRUN_SLACK,
    MissingReference,
    Overlay,
    Planes,
    SeedDecoder,
    SeedEncoder,
    chroma_mask,
    roi_map,
)
from shared.codec.rangecoder import min_bytes_read, new_decoder, new_model
from shared.codec.x264 import split_i420

if TYPE_CHECKING:
    from shared.codec.x264 import H264Decoder

MAGIC = b"TC"
VERSION = 1
CODECS = {"seed": 0, "x264": 1}
NO_MASK = 0xFFFFFFFF
FLAG_MASK, FLAG_KEY = 1, 2
_HEAD = struct.Struct(">2sBBIBIHH")
Codec = Literal["seed", "x264"]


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


def _fills(roi: NDArray[np.uint8], shapes: list[tuple[int, ...]]) -> list[NDArray[np.bool_]]:
    """Per plane, the samples of the macroblocks wholly inside the ROI (``roi``: the
    macroblock map of :func:`~shared.codec.lossy.roi_map`)."""
    out = []
    for i, shape in enumerate(shapes):
        s = 16 if i == 0 else 8
        m = np.repeat(np.repeat(roi.astype(np.bool_), s, axis=0), s, axis=1)
        out.append(np.ascontiguousarray(m[: shape[0], : shape[1]]))
    return out


def _flatten_fills(planes: Planes, fills: list[NDArray[np.bool_]]) -> Planes:
    """Grey over the samples of ``fills`` (see :func:`_flatten`)."""
    out = [p.copy() for p in planes]
    for p, m in zip(out, fills, strict=True):
        p[m] = 128
    return out


def _flatten(planes: Planes, roi: NDArray[np.uint8]) -> Planes:
    """Grey over the macroblocks wholly inside the ROI (the x264 layer need not code them)."""
    return _flatten_fills(planes, _fills(roi, [p.shape for p in planes]))


@dataclass
class _Roi:
    """What an encoder derives from one ROI mask, kept while the mask stays the same: the
    planes' masks, the x264 layer's flattened samples, the coded mask."""

    mask: NDArray[np.bool_]
    masks: Masks
    fills: list[NDArray[np.bool_]] | None = None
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
        if codec not in CODECS:
            raise CodecError(f"--codec is seed or x264, not {codec!r}")
        self.width, self.height, self.codec = width, height, codec
        self._seed: SeedEncoder | None = None
        self._x264 = None
        if codec == "seed":
            self._seed = SeedEncoder(width, height, qp, gop, bframes, bitrate, fps)
        else:
            from shared.codec.x264 import X264Encoder

            if width % 2 or height % 2:
                raise CodecError(f"picture size {width}x{height} must be even")
            self._x264 = X264Encoder(
                width, height, fps, bitrate, preset=preset, gop=gop, qp=None if bitrate else qp
            )
        self._waiting: dict[int, tuple[Planes, NDArray[np.bool_] | None]] = {}
        self._frame = 0
        self._sent: NDArray[np.bool_] | None = None
        self._sent_frame = NO_MASK
        self._key = False
        self._roi: _Roi | None = None

    def _roi_of(self, mask: NDArray[np.bool_]) -> _Roi:
        """The derived masks of ``mask`` (computed again only when the mask changes)."""
        roi = self._roi
        if roi is None or not np.array_equal(roi.mask, mask):
            roi = self._roi = _Roi(mask.copy(), masks_of(mask))
        return roi

    def request_key(self) -> None:
        """Make the next unit a key unit (a receiver lost one)."""
        self._key = True
        if self._seed is not None:
            self._seed.request_key()

    def encode(self, planes: Planes, mask: NDArray[np.bool_] | None = None) -> list[CompositeUnit]:
        """Take the next picture and its ROI (luma-sized bool mask, or None)."""
        h, w = self.height, self.width
        if mask is not None:
            mask = np.asarray(mask)
            if mask.shape != (h, w) or mask.dtype != np.bool_:
                raise CodecError(f"the ROI mask must be a ({h}, {w}) bool array")
            if not mask.any():
                mask = None
        frame = self._frame
        self._frame += 1
        if self._seed is not None:
            overlay = Overlay(self._roi_of(mask).masks, planes) if mask is not None else None
            self._waiting[frame] = (planes, mask)
            units = self._seed.encode(planes, overlay)
            return [self._wrap(u.frame, u.kind == KIND_I, u.data, u.planes) for u in units]
        assert self._x264 is not None
        want = [(h, w), (h // 2, w // 2), (h // 2, w // 2)]
        if len(planes) != 3 or any(
            np.asarray(p).shape != s for p, s in zip(planes, want, strict=True)
        ):
            raise CodecError(
                f"a picture is 4:2:0 planes of {w}x{h}, {w // 2}x{h // 2}, {w // 2}x{h // 2}"
            )
        self._waiting[frame] = (planes, mask)
        lossy = planes
        if mask is not None:
            roi = self._roi_of(mask)
            if roi.fills is None:
                h16, w16 = -(-h // 16) * 16, -(-w // 16) * 16
                mbs = roi_map(Overlay(roi.masks, planes), h16, w16)
                roi.fills = _fills(mbs, [np.asarray(p).shape for p in planes])
            lossy = _flatten_fills(planes, roi.fills)
        au, key = self._x264.encode_planes(lossy, key=self._key)
        self._key = False
        return [self._wrap(frame, key, au, None)]

    def flush(self) -> list[CompositeUnit]:
        """The units of the pictures still waiting (the seed coder's B pictures)."""
        if self._seed is None:
            return []
        return [self._wrap(u.frame, u.kind == KIND_I, u.data, u.planes) for u in self._seed.flush()]

    def _wrap(self, frame: int, key: bool, lossy: bytes, rec: Planes | None) -> CompositeUnit:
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
        self._seed = SeedDecoder()
        self._h264: H264Decoder | None = None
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
        rd = lossless.Reader(data[:-4])
        rd.pos = _HEAD.size
        skip = not exact and codec == CODECS["x264"]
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
        if codec == CODECS["seed"]:
            pic = self._seed.decode(lossy, overlay)
            if pic.frame != frame:
                raise CodecError("corrupt composite unit: the layers disagree on the picture")
            planes = pic.planes
        elif skip:
            planes = self._skip_h264(lossy, w, h)
        else:
            planes = self._decode_h264(lossy, w, h, overlay)
        if flags & FLAG_MASK:
            self._mask, self._mask_raw, self._mask_frame = mask, raw, frame
            self._shape = (h, w)
        return CompositeFrame(frame, planes, mask)

    def _skip_h264(self, au: bytes, w: int, h: int) -> Planes:
        from shared.codec.x264 import H264Decoder as Decoder

        if self._h264 is None:
            self._h264 = Decoder()
        frame = self._h264.decode_frame(au)
        if frame is None or (frame.height, frame.width) != (h, w):
            raise MissingReference("the H.264 layer gave no picture (no key frame yet, or damaged)")
        return []

    def _decode_h264(self, au: bytes, w: int, h: int, overlay: Overlay | None) -> Planes:
        from shared.codec.x264 import H264Decoder as Decoder

        if self._h264 is None:
            self._h264 = Decoder()
        planes = self._h264.decode(au)
        if planes is None or planes[0].shape != (h, w):
            raise MissingReference("the H.264 layer gave no picture (no key frame yet, or damaged)")
        if overlay is not None:
            for p, m, s in zip(planes, overlay.masks, overlay.samples, strict=True):
                p[m] = s[m]
        return planes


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
    if codec == "seed":
        enc = SeedEncoder(even.shape[1], even.shape[0], qp=qp, gop=1, bframes=0)
        lossy = enc.encode(planes, overlay)[0].data
    elif codec == "x264":
        from shared.codec.x264 import X264Encoder

        x = X264Encoder(even.shape[1], even.shape[0], qp=qp, preset="medium", gop=1)
        if overlay is not None:
            eh, ew = even.shape[:2]
            planes = _flatten(planes, roi_map(overlay, -(-eh // 16) * 16, -(-ew // 16) * 16))
        lossy, _ = x.encode_planes(planes, key=True)
    else:
        raise CodecError(f"--codec is seed or x264, not {codec!r}")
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
    if codec == CODECS["seed"]:
        planes = SeedDecoder().decode(lossy, overlay).planes
    else:
        from shared.codec.x264 import H264Decoder

        got = H264Decoder().decode(lossy)
        if got is None:
            raise CodecError("corrupt image: the H.264 layer does not decode")
        planes = got
    if planes[0].shape != (h + h % 2, w + w % 2):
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
