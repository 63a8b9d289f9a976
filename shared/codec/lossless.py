"""The lossless ROI coder's bitstream: what :func:`encode` writes and :func:`decode` reads.

Layout (big-endian)::

    magic "TMLS" | version u8 | mode u8 | flags u8 | width u32 | height u32
    roi kind u8 (0 whole image, 1 rectangle x y w h u32 x4, 2 bitmap: length u32 + bytes)
    crc32 u32 of the ROI samples (raster order, channels interleaved, little-endian)
    planes u8, then per plane: kind u8 (bit 0: value indices, followed by the value table:
    length u32 + zlib-compressed bitmap of the values used; bit 1: MED predictor, else GAP),
    length u32 + range-coded bytes

Modes: 0 gray 8-bit, 1 gray 16-bit, 2 RGB 8-bit. Flags: bit 0 MED everywhere, bit 4 the
predictor chosen per plane (else GAP everywhere), bit 1 no context correction, bit 2 joint
coding of four, bit 3 no colour transform (RGB planes coded as they are; else JPEG 2000's
reversible colour transform, RCT), bit 5 the seed's ML residual estimate (``seed-ml``: the
mode per (W, N, NW, NE) context, not the mean; needs the correction, and no bit 2 without
bit 6), bit 6 with bit 2 the seed's joint symbol of four over the full alphabet
(``seed-joint4``; else the escape-to-single ternary code). Bits 5 and 6 came later: a stream
without them reads as before; a decoder refuses any other bit.

Decoding checks everything before it allocates: the magic, the version, a known mode, the
dimensions against ``max_pixels``, every length against the bytes present, and the bytes
present against the least the claimed picture can code to (each coded pixel, and each pixel
of an ROI bitmap, costs at least one adaptive decision: :func:`~shared.codec.rangecoder.
min_bytes_read`), so a few bytes claiming a huge picture are refused before the decoder
allocates for it; a truncated or corrupted payload shows up as the range decoder running
off the end, a sample out of range, or the CRC, and raises :class:`CodecError` naming which.
"""

from __future__ import annotations

import struct
import threading
import zlib
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Literal, TypeVar

import numpy as np
from numpy.typing import NDArray

from shared.codec import masks, planecoder
from shared.codec.errors import CodecError as CodecError  # re-exported: its first home
from shared.codec.rangecoder import finish, min_bytes_read, new_decoder, new_encoder, new_model

MAGIC = b"TMLS"
VERSION = 1
MODES = {0: ("gray", 8), 1: ("gray", 16), 2: ("rgb", 8)}
FLAG_MED, FLAG_NO_CORRECTION, FLAG_JOINT, FLAG_NO_RCT, FLAG_AUTO = 1, 2, 4, 8, 16
FLAG_ML, FLAG_JOINT_FULL = 32, 64
_KNOWN_FLAGS = (
    FLAG_MED | FLAG_NO_CORRECTION | FLAG_JOINT | FLAG_NO_RCT | FLAG_AUTO | FLAG_ML | FLAG_JOINT_FULL
)
ROI_WHOLE, ROI_RECT, ROI_BITMAP = 0, 1, 2
PLANE_PLAIN, PLANE_PACKED, PLANE_MED = 0, 1, 2  # plane kind bits: packed, MED predictor
#: "auto" takes MED only when its residual entropy estimate is this much below GAP's (the
#: estimate ignores the context correction, which helps GAP more on natural images).
MED_MARGIN = 0.97
#: Histogram packing is tried when a plane uses at most this share of its value range (the
#: smaller result is kept): sparse histograms (sensor bit depth below 8, contrast
#: stretched scans, graphics) code far better as value indices.
PACK_RATIO = 0.9
#: Default ceiling on width x height a decoder accepts (a hostile header cannot make it
#: allocate more): 64 Mpx.
MAX_PIXELS = 1 << 26
MAX_SIDE = 1 << 16
_HEAD = struct.Struct(">4sBBBII")


@dataclass(frozen=True)
class LosslessOptions:
    """Coder variant. The defaults are the measured best (``telemed bench lossless``).

    ``predictor="auto"`` picks GAP or MED per plane from a quick residual-entropy estimate
    (MED wins on graphics-like pictures with flat areas and hard edges); the choice is
    recorded per plane in the stream.

    The seed's letter (``telemed bench lossless`` measures both against the default):
    ``estimate="ml"`` (``seed-ml``) takes as the residual estimate the most probable residual
    of the context of the quantised (W, N, NW, NE) differences, not the mean error of the
    texture context (needs ``correction``); ``joint=True, joint_alphabet="full"``
    (``seed-joint4``) codes four residuals as one symbol over the full alphabet (8 values per
    component, the last an escape), not the ternary symbol that escapes to single coding.
    ``estimate="ml"`` codes per symbol or with the full joint alphabet.
    """

    predictor: Literal["auto", "gap", "med"] = "auto"
    correction: bool = True
    joint: bool = False
    colour_transform: bool = True
    estimate: Literal["mean", "ml"] = "mean"
    joint_alphabet: Literal["ternary", "full"] = "ternary"

    def __post_init__(self) -> None:
        if self.estimate == "ml" and not self.correction:
            raise CodecError("estimate='ml' is a context correction: it needs correction=True")
        if self.joint_alphabet == "full" and not self.joint:
            raise CodecError("joint_alphabet='full' needs joint=True")
        if self.estimate == "ml" and self.joint and self.joint_alphabet != "full":
            raise CodecError("estimate='ml' codes per symbol or with joint_alphabet='full'")

    @property
    def seed(self) -> bool:
        """Whether the seed's kernel (:func:`planecoder.code_plane_seed`) codes the planes."""
        return self.estimate == "ml" or self.joint_alphabet == "full"

    @property
    def flags(self) -> int:
        return (
            (FLAG_MED if self.predictor == "med" else 0)
            | (FLAG_AUTO if self.predictor == "auto" else 0)
            | (0 if self.correction else FLAG_NO_CORRECTION)
            | (FLAG_JOINT if self.joint else 0)
            | (0 if self.colour_transform else FLAG_NO_RCT)
            | (FLAG_ML if self.estimate == "ml" else 0)
            | (FLAG_JOINT_FULL if self.joint_alphabet == "full" else 0)
        )

    @classmethod
    def from_flags(cls, flags: int) -> LosslessOptions:
        if flags & ~_KNOWN_FLAGS:
            raise CodecError(f"unknown coder flags 0x{flags:02x}")
        if (
            (flags & FLAG_MED and flags & FLAG_AUTO)
            or (flags & FLAG_ML and flags & FLAG_NO_CORRECTION)
            or (flags & FLAG_JOINT_FULL and not flags & FLAG_JOINT)
            or (flags & FLAG_ML and flags & FLAG_JOINT and not flags & FLAG_JOINT_FULL)
        ):
            raise CodecError(f"contradictory coder flags 0x{flags:02x}")
        return cls(
            predictor="auto" if flags & FLAG_AUTO else ("med" if flags & FLAG_MED else "gap"),
            correction=not flags & FLAG_NO_CORRECTION,
            joint=bool(flags & FLAG_JOINT),
            colour_transform=not flags & FLAG_NO_RCT,
            estimate="ml" if flags & FLAG_ML else "mean",
            joint_alphabet="full" if flags & FLAG_JOINT_FULL else "ternary",
        )


@dataclass(frozen=True)
class Decoded:
    """A decoded image: (H, W) or (H, W, 3) samples (zero outside the ROI) and the ROI."""

    image: NDArray[np.generic]
    mask: NDArray[np.bool_]


def _mode_of(image: NDArray[np.generic]) -> int:
    if image.ndim == 2 and image.dtype == np.uint8:
        return 0
    if image.ndim == 2 and image.dtype == np.uint16:
        return 1
    if image.ndim == 3 and image.shape[2] == 3 and image.dtype == np.uint8:
        return 2
    raise CodecError(
        f"cannot code a {image.dtype} image of shape {image.shape}: "
        "need 8- or 16-bit gray (H, W) or 8-bit RGB (H, W, 3)"
    )


def rct_forward(rgb: NDArray[np.uint8]) -> list[NDArray[np.int32]]:
    """JPEG 2000's reversible colour transform: Y, Cb + 255, Cr + 255 (0..255, 0..510)."""
    r, g, b = (rgb[..., i].astype(np.int32) for i in range(3))
    return [(r + 2 * g + b) >> 2, b - g + 255, r - g + 255]


def rct_inverse(
    y: NDArray[np.int32], cb: NDArray[np.int32], cr: NDArray[np.int32]
) -> NDArray[np.int32]:
    """Inverse of :func:`rct_forward`, (H, W, 3) int32."""
    cb, cr = cb - 255, cr - 255
    g = y - ((cb + cr) >> 2)
    return np.stack([cr + g, g, cb + g], axis=-1)


def _crc(image: NDArray[np.generic], mask: NDArray[np.bool_]) -> int:
    samples = np.ascontiguousarray(image[mask]).astype(image.dtype.newbyteorder("<"))
    return zlib.crc32(samples.tobytes()) & 0xFFFFFFFF


def _code(
    plane: NDArray[np.int32],
    mask: NDArray[np.uint8],
    side: NDArray[np.uint8],
    maxval: int,
    options: LosslessOptions,
    pred: int,
    decode: bool,
    st: NDArray[np.int64],
    buf: NDArray[np.uint8],
    model: NDArray[np.int32],
    level: NDArray[np.uint8],
) -> None:
    """Run the plane kernel of ``options`` (the default's or the seed's) once."""
    if options.seed:
        planecoder.code_plane_seed(
            plane, mask, side, maxval, pred, options.correction, options.estimate == "ml",
            options.joint_alphabet == "full", decode, st, buf, model, level,
        )  # fmt: skip
    else:
        planecoder.code_plane(
            plane, mask, side, maxval, pred, options.correction, options.joint, decode, st,
            buf, model, level,
        )  # fmt: skip


def _model_size(options: LosslessOptions) -> int:
    if options.seed:
        return planecoder.seed_model_size(options.joint_alphabet == "full")
    return planecoder.model_size()


def _run_plane(
    plane: NDArray[np.int32],
    mask: NDArray[np.uint8],
    side: NDArray[np.uint8],
    maxval: int,
    options: LosslessOptions,
    decode: bool,
    data: NDArray[np.uint8] | None = None,
    pred: int = 0,
) -> tuple[bytes, NDArray[np.uint8]]:
    """Encode a plane (returns its bytes) or decode one from ``data`` (into ``plane``)."""
    model = new_model(_model_size(options))
    level = np.zeros(plane.shape, np.uint8)
    if decode:
        assert data is not None
        st = new_decoder(data)
        _code(plane, mask, side, maxval, options, pred, True, st, data, model, level)
        if st[3] >= 1 << 20:
            raise CodecError("corrupt stream: a decoded sample is out of range")
        if st[3] > 0:
            raise CodecError("truncated stream: the plane's data ends early")
        return b"", level
    size = int(mask.sum()) * (3 if maxval > 255 else 2) + 1024
    while True:
        buf = np.zeros(size, np.uint8)
        st = new_encoder()
        _code(plane, mask, side, maxval, options, pred, False, st, buf, model, level)
        n = finish(st, buf)
        if n <= size:
            return buf[:n].tobytes(), level
        size, (model) = n + 1024, new_model(_model_size(options))
        level = np.zeros(plane.shape, np.uint8)


def _planes(
    image: NDArray[np.generic], mode: int, options: LosslessOptions
) -> list[tuple[NDArray[np.int32], int]]:
    if mode == 2:
        if options.colour_transform:
            y, cb, cr = rct_forward(image.astype(np.uint8))
            return [(y, 255), (cb, 510), (cr, 510)]
        return [(image[..., i].astype(np.int32), 255) for i in range(3)]
    return [(image.astype(np.int32), 65535 if mode == 1 else 255)]


def _plane_maxvals(mode: int, options: LosslessOptions) -> list[int]:
    """Largest sample of each coded plane (RCT chroma carries an offset of 255)."""
    if mode == 2:
        return [255, 510, 510] if options.colour_transform else [255, 255, 255]
    return [65535 if mode == 1 else 255]


def encode(
    image: NDArray[np.generic],
    roi: NDArray[np.bool_] | tuple[int, int, int, int] | None = None,
    options: LosslessOptions | None = None,
) -> bytes:
    """Code ``image`` losslessly over the ROI.

    Parameters
    ----------
    image : (H, W) uint8/uint16 or (H, W, 3) uint8 (R, G, B)
    roi : None, (x, y, w, h) rectangle, or (H, W) bool mask
        The pixels to code; the rest are not coded (the lossy layer's job).
    options : LosslessOptions
    """
    options = options or LosslessOptions()
    mode = _mode_of(image)
    h, w = image.shape[:2]
    if not (1 <= h < MAX_SIDE and 1 <= w < MAX_SIDE) or h * w > MAX_PIXELS:
        raise CodecError(f"image {w}x{h} is outside 1..{MAX_SIDE - 1} per side / {MAX_PIXELS} px")
    roi_bytes = struct.pack(">B", ROI_WHOLE)
    if roi is None:
        mask = np.ones((h, w), np.bool_)
    elif isinstance(roi, tuple):
        x0, y0, rw, rh = (int(v) for v in roi)
        if not (0 <= x0 and 0 <= y0 and rw > 0 and rh > 0 and x0 + rw <= w and y0 + rh <= h):
            raise CodecError(f"ROI rectangle {roi} is not inside the {w}x{h} image")
        mask = masks.rectangle_mask((h, w), x0, y0, rw, rh)
        roi_bytes = struct.pack(">BIIII", ROI_RECT, x0, y0, rw, rh)
    else:
        mask = np.asarray(roi)
        if mask.shape != (h, w) or mask.dtype != np.bool_:
            raise CodecError(
                f"ROI mask must be a ({h}, {w}) bool array, got {mask.dtype} {mask.shape}"
            )
        if not mask.any():
            raise CodecError("the ROI mask is empty")
        coded = mask_bytes(mask)
        roi_bytes = struct.pack(">BI", ROI_BITMAP, len(coded)) + coded
    mask_u8 = mask.astype(np.uint8)
    out = [_HEAD.pack(MAGIC, VERSION, mode, options.flags, w, h), roi_bytes]
    out.append(struct.pack(">I", _crc(image, mask)))
    planes = _planes(image, mode, options)
    out.append(struct.pack(">B", len(planes)))
    side = np.zeros((h, w), np.uint8)
    for i, (plane, maxval) in enumerate(planes):
        kind, samples, top = PLANE_PLAIN, plane, maxval
        table = b""
        roi_values = plane[mask] if roi is not None else plane.ravel()
        used = np.flatnonzero(np.bincount(roi_values, minlength=maxval + 1)).astype(np.int32)
        known: tuple[float, float] | None = None  # (GAP, MED) residual bits of ``samples``
        if used.size <= PACK_RATIO * (maxval + 1):
            # A sparse histogram: value indices may code smaller; a cheap entropy estimate
            # of the two decides (coding both would halve the encoder's speed).
            lookup = np.zeros(maxval + 1, np.int32)
            lookup[used] = np.arange(used.size, dtype=np.int32)
            index = lookup[plane]
            present = np.zeros(maxval + 1, np.bool_)
            present[used] = True
            packed_table = zlib.compress(np.packbits(present).tobytes(), 9)
            if options.predictor == "auto":  # both predictors' estimates in one pass each
                plain = planecoder.residual_bits_both(plane, mask_u8, maxval)
                packed = planecoder.residual_bits_both(index, mask_u8, int(used.size) - 1)
                gain_bits = plain[1] - packed[1]
            else:
                gain_bits = planecoder.residual_bits(
                    plane, mask_u8, maxval, planecoder.PRED_MED
                ) - planecoder.residual_bits(
                    index, mask_u8, int(used.size) - 1, planecoder.PRED_MED
                )
            if gain_bits > 8 * (len(packed_table) + 4):
                kind, samples, top = PLANE_PACKED, index, int(used.size) - 1
                table = struct.pack(">I", len(packed_table)) + packed_table
            if options.predictor == "auto":
                known = packed if kind == PLANE_PACKED else plain
        pred = _choose_predictor(samples, mask_u8, top, options, known)
        if pred == planecoder.PRED_MED:
            kind |= PLANE_MED
        data, level = _run_plane(samples, mask_u8, side, top, options, False, pred=pred)
        if len(planes) == 3 and options.colour_transform:
            side = level if i == 0 else np.maximum(side, level)  # chroma: max of the levels so far
        out.append(struct.pack(">B", kind) + table + struct.pack(">I", len(data)) + data)
    return b"".join(out)


def _choose_predictor(
    samples: NDArray[np.int32],
    mask: NDArray[np.uint8],
    maxval: int,
    options: LosslessOptions,
    known: tuple[float, float] | None = None,
) -> int:
    """The plane's predictor; ``known``: the (GAP, MED) residual bits of ``samples`` when
    the caller has them (:func:`planecoder.residual_bits_both`)."""
    if options.predictor == "gap":
        return planecoder.PRED_GAP
    if options.predictor == "med":
        return planecoder.PRED_MED
    gap, med = known if known is not None else planecoder.residual_bits_both(samples, mask, maxval)
    return planecoder.PRED_MED if med < MED_MARGIN * gap else planecoder.PRED_GAP


def mask_bytes(mask: NDArray[np.bool_]) -> bytes:
    """The ROI bitmap, range coded (:func:`shared.codec.masks.code_mask`)."""
    model = new_model(masks.MASK_CONTEXTS)
    size = mask.size // 4 + 1024
    buf = np.zeros(size, np.uint8)
    st = new_encoder()
    masks.code_mask(mask.astype(np.uint8), False, st, buf, model, masks.template())
    n = finish(st, buf)
    if n > size:  # cannot happen for a bitmap (<= ~1.01 bit per pixel), but never truncate
        raise CodecError("internal: mask coder overflow")
    return buf[:n].tobytes()


def _value_table(rd: Reader, maxval: int, i: int) -> NDArray[np.int32]:
    """The sorted sample values a packed plane's indices stand for."""
    (n,) = rd.unpack(">I", f"plane {i}'s value table length")
    if n > 2 * (maxval + 1) // 8 + 64:
        raise CodecError(f"corrupt stream: plane {i}'s value table is {n} bytes")
    try:
        bits = zlib.decompressobj().decompress(
            rd.take(n, f"plane {i}'s value table"), (maxval + 8) // 8
        )
    except zlib.error as exc:
        raise CodecError(f"corrupt stream: plane {i}'s value table: {exc}") from None
    if len(bits) != (maxval + 8) // 8:
        raise CodecError(f"corrupt stream: plane {i}'s value table has the wrong size")
    present = np.unpackbits(np.frombuffer(bits, np.uint8))[: maxval + 1].astype(np.bool_)
    values = np.flatnonzero(present).astype(np.int32)
    if values.size < 1:
        raise CodecError(f"corrupt stream: plane {i}'s value table is empty")
    return values


class Reader:
    """Reads a stream's fields in order; a field past the end raises :class:`CodecError`."""

    def __init__(self, data: bytes) -> None:
        self.data = data
        self.pos = 0

    def take(self, n: int, what: str) -> bytes:
        if n < 0 or self.pos + n > len(self.data):
            raise CodecError(
                f"truncated stream: {what} needs {n} bytes, {len(self.data) - self.pos} left"
            )
        chunk = self.data[self.pos : self.pos + n]
        self.pos += n
        return chunk

    def unpack(self, fmt: str, what: str) -> tuple[int, ...]:
        s = struct.Struct(fmt)
        return s.unpack(self.take(s.size, what))

    def left(self) -> int:
        return len(self.data) - self.pos


def plane_floor(coded: int, options: LosslessOptions | None = None) -> int:
    """The fewest bytes a plane of ``coded`` ROI pixels codes to under ``options``.

    Every pixel costs one decision at least, in a fresh model of
    :func:`planecoder.model_size` contexts; with the seed's joint symbol (whose model is
    large) one decision per four pixels at least at one of
    :data:`planecoder.SEED_FIRST_CONTEXTS` contexts (a group's first decision or a single
    pixel's zero flag): decisions elsewhere only narrow the range further.
    """
    if options is not None and options.joint_alphabet == "full":
        return min_bytes_read((coded + 3) // 4, planecoder.SEED_FIRST_CONTEXTS)
    return min_bytes_read(coded, planecoder.model_size())


def _check_planes_fit(
    rd: Reader, w: int, h: int, coded: int, n_planes: int, options: LosslessOptions
) -> None:
    """Refuse, before allocating the planes, a stream too short for ``n_planes`` planes of
    ``coded`` pixels (what follows the ROI: checksum, plane count, per plane kind, length
    and data)."""
    need = 4 + 1 + n_planes * (1 + 4 + plane_floor(coded, options))
    if rd.left() < need:
        raise CodecError(
            f"truncated stream: a {w}x{h} image with {coded} coded pixels needs at least "
            f"{need} more bytes, {rd.left()} left"
        )


def decode(data: bytes, max_pixels: int = MAX_PIXELS) -> Decoded:
    """Decode a stream written by :func:`encode`.

    Raises
    ------
    CodecError
        Not one of our streams, an unsupported version, dimensions above ``max_pixels``,
        truncation, corruption, or a checksum mismatch.
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError("a stream must be bytes")
    rd = Reader(bytes(data))
    magic, version, mode, flags, w, h = _HEAD.unpack(rd.take(_HEAD.size, "the header"))
    if magic != MAGIC:
        raise CodecError("not a telemed lossless stream (bad magic)")
    if version != VERSION:
        raise CodecError(
            f"stream version {version} is not supported (this decoder reads {VERSION})"
        )
    if mode not in MODES:
        raise CodecError(f"unknown colour mode {mode}")
    options = LosslessOptions.from_flags(flags)
    if not (1 <= w < MAX_SIDE and 1 <= h < MAX_SIDE) or w * h > max_pixels:
        raise CodecError(f"image {w}x{h} exceeds the decoder's limit ({max_pixels} pixels)")
    kind_name, bits = MODES[mode]
    expected = 3 if kind_name == "rgb" else 1
    (kind,) = rd.unpack(">B", "the ROI kind")
    if kind == ROI_WHOLE:
        _check_planes_fit(rd, w, h, w * h, expected, options)
        mask = np.ones((h, w), np.bool_)
    elif kind == ROI_RECT:
        x0, y0, rw, rh = rd.unpack(">IIII", "the ROI rectangle")
        if not (rw > 0 and rh > 0 and x0 + rw <= w and y0 + rh <= h):
            raise CodecError(f"ROI rectangle ({x0}, {y0}, {rw}, {rh}) is outside the image")
        _check_planes_fit(rd, w, h, rw * rh, expected, options)
        mask = masks.rectangle_mask((h, w), x0, y0, rw, rh)
    elif kind == ROI_BITMAP:
        (n,) = rd.unpack(">I", "the ROI bitmap length")
        floor = min_bytes_read(w * h, masks.MASK_CONTEXTS)
        if n < floor:
            raise CodecError(
                f"truncated stream: the ROI bitmap of a {w}x{h} image needs at least "
                f"{floor} bytes, it has {n}"
            )
        coded = np.frombuffer(rd.take(n, "the ROI bitmap"), np.uint8).copy()
        model = new_model(masks.MASK_CONTEXTS)
        st = new_decoder(coded)
        bitmap = np.zeros((h, w), np.uint8)
        masks.code_mask(bitmap, True, st, coded, model, masks.template())
        if st[3] > 0:
            raise CodecError("truncated stream: the ROI bitmap ends early")
        mask = bitmap.astype(np.bool_)
        if not mask.any():
            raise CodecError("corrupt stream: the ROI bitmap is empty")
        _check_planes_fit(rd, w, h, int(np.count_nonzero(mask)), expected, options)
    else:
        raise CodecError(f"unknown ROI kind {kind}")
    (crc,) = rd.unpack(">I", "the checksum")
    (n_planes,) = rd.unpack(">B", "the plane count")
    if n_planes != expected:
        raise CodecError(f"{n_planes} planes for a {kind_name} image (need {expected})")
    mask_u8 = mask.astype(np.uint8)
    side = np.zeros((h, w), np.uint8)
    floor = plane_floor(int(np.count_nonzero(mask)), options)
    decoded = []
    for i, maxval in enumerate(_plane_maxvals(mode, options)):
        (kind_of_plane,) = rd.unpack(">B", f"plane {i}'s kind")
        if kind_of_plane & ~(PLANE_PACKED | PLANE_MED):
            raise CodecError(f"unknown kind {kind_of_plane} of plane {i}")
        if options.predictor != "auto" and bool(kind_of_plane & PLANE_MED) != (
            options.predictor == "med"
        ):
            raise CodecError(f"corrupt stream: plane {i}'s predictor contradicts the flags")
        pred = planecoder.PRED_MED if kind_of_plane & PLANE_MED else planecoder.PRED_GAP
        values = _value_table(rd, maxval, i) if kind_of_plane & PLANE_PACKED else None
        (n,) = rd.unpack(">I", f"plane {i}'s length")
        if n < floor:
            raise CodecError(f"truncated stream: plane {i} needs at least {floor} bytes, has {n}")
        payload = np.frombuffer(rd.take(n, f"plane {i}"), np.uint8).copy()  # numba: writable
        plane = np.zeros((h, w), np.int32)
        top = maxval if values is None else int(values.size) - 1
        _, level = _run_plane(plane, mask_u8, side, top, options, True, payload, pred)
        if values is not None:
            plane = values[np.clip(plane, 0, top)]
        if expected == 3 and options.colour_transform:
            side = level if i == 0 else np.maximum(side, level)  # chroma: max of the levels so far
        decoded.append(plane)
    if rd.pos != len(rd.data):
        raise CodecError(f"corrupt stream: {len(rd.data) - rd.pos} bytes after the last plane")
    if expected == 3:
        rgb = rct_inverse(*decoded) if options.colour_transform else np.stack(decoded, axis=-1)
        rgb[~mask] = 0  # outside the ROI the planes hold predictions, not samples
        if np.any((rgb < 0) | (rgb > 255)):
            raise CodecError("corrupt stream: colour samples out of range")
        image: NDArray[np.generic] = rgb.astype(np.uint8)
    else:
        image = decoded[0].astype(np.uint8 if bits == 8 else np.uint16)
    image[~mask] = 0
    if _crc(image, mask) != crc:
        raise CodecError("corrupt stream: the decoded pixels fail the checksum")
    return Decoded(image, mask)


_T = TypeVar("_T")
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _map_planes(fn: Callable[[int], _T], n: int, threads: int) -> list[_T]:
    """``[fn(0), ..., fn(n - 1)]``, on up to ``threads`` threads (the plane kernels release
    the GIL); the results in order, whatever thread ran them."""
    if threads <= 1 or n <= 1:
        return [fn(i) for i in range(n)]
    global _POOL  # noqa: PLW0603 - one pool per process, made on first use
    with _POOL_LOCK:
        if _POOL is None or _POOL._max_workers < threads:  # noqa: SLF001
            _POOL = ThreadPoolExecutor(max_workers=threads, thread_name_prefix="lossless")
        pool = _POOL
    return list(pool.map(fn, range(n)))


def encode_masked(
    planes: Sequence[NDArray[np.uint8]], masks: Sequence[NDArray[np.bool_]], threads: int = 1
) -> bytes:
    """The samples of 8-bit ``planes`` under ``masks`` (no header: the composite frame's
    lossless layer, whose masks both sides already hold): per plane length u32 + bytes.

    ``threads`` > 1 codes the planes side by side (they are independent: no side context);
    the output is the same byte for byte.
    """
    options = LosslessOptions(predictor="gap")

    def one(i: int) -> bytes:
        plane, mask = planes[i], masks[i]
        if not mask.any():
            return struct.pack(">I", 0)
        side = np.zeros(plane.shape, np.uint8)
        data, _ = _run_plane(
            plane.astype(np.int32), mask.astype(np.uint8), side, 255, options, False
        )
        return struct.pack(">I", len(data)) + data

    if len(planes) != len(masks):
        raise ValueError("encode_masked: as many masks as planes")
    return b"".join(_map_planes(one, len(planes), threads))


def decode_masked(
    data: bytes, masks: Sequence[NDArray[np.bool_]], threads: int = 1
) -> list[NDArray[np.uint8]]:
    """Inverse of :func:`encode_masked`: planes exact under ``masks``, zero elsewhere
    (``threads`` > 1: the planes decoded side by side, the same result).

    Raises
    ------
    CodecError
        Truncated or corrupt layer data.
    """
    rd = Reader(bytes(data))
    options = LosslessOptions(predictor="gap")
    payloads: list[NDArray[np.uint8] | None] = []
    for i, mask in enumerate(masks):  # every length checked before anything is decoded
        (n,) = rd.unpack(">I", f"ROI plane {i}'s length")
        coded = int(np.count_nonzero(mask))
        if coded:
            if n == 0:
                raise CodecError(f"corrupt stream: ROI plane {i} is empty but its mask is not")
            if n < plane_floor(coded):
                raise CodecError(
                    f"truncated stream: ROI plane {i} of {coded} pixels needs at least "
                    f"{plane_floor(coded)} bytes, has {n}"
                )
            payloads.append(np.frombuffer(rd.take(n, f"ROI plane {i}"), np.uint8).copy())
        elif n:
            raise CodecError(f"corrupt stream: ROI plane {i} has data but no mask")
        else:
            payloads.append(None)
    if rd.pos != len(rd.data):
        raise CodecError(f"corrupt stream: {len(rd.data) - rd.pos} bytes after the ROI layer")

    def one(i: int) -> NDArray[np.uint8]:
        mask, payload = masks[i], payloads[i]
        plane = np.zeros(mask.shape, np.int32)
        if payload is not None:
            side = np.zeros(mask.shape, np.uint8)
            _run_plane(plane, mask.astype(np.uint8), side, 255, options, True, payload)
        out = np.where(mask, plane, 0)
        if np.any((out < 0) | (out > 255)):
            raise CodecError(f"corrupt stream: ROI plane {i} has samples out of range")
        return out.astype(np.uint8)

    return _map_planes(one, len(masks), threads)
