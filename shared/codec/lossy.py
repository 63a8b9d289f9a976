"""The seed's lossy video coder: access units, GOP structure, rate control (section 4).

A stream is a sequence of **access units**, one picture each, in coding order. Every unit
carries everything needed to parse it (size, type, QP, which pictures it references, the
ROI macroblocks) and a CRC-32, so a damaged or truncated unit is refused with a specific
:class:`CodecError` and the decoder goes on with the next (an I unit whose payload is shorter
than the least its picture size can code to is refused before anything is allocated for
the picture, and a payload that runs out stops the decode there: the work a unit costs is
bounded by its length, not by the picture size it claims); a unit whose reference is
missing raises :class:`MissingReference` (the receiver asks for a key frame), and decoding
recovers at the next I picture.

Layout (big-endian)::

    magic "TV" | version u8 | kind u8 (0 I, 1 P, 2 B) | frame u32 | ref0 u32 | ref1 u32
    | qp u8 | flags u8 | width u16 | height u16 | payload length u32
    [flags bit 0: ROI macroblock map: length u16 + zlib(packbits(map))]
    payload (range-coded) | crc32 u32 of everything before it

GOP: I, then P every third picture with two B pictures between (coding order I0 P3 B1 B2
P6 B4 B5 ...); a new GOP starts at ``gop`` pictures, at half that while the motion is
high, and at a scene cut (a picture that predicts from its predecessor no better than
from itself). QP: P pictures at the stream QP, I at QP - 3, B at QP + 2 (x264's default
ratios); with a target bit rate the QP follows the bits spent.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.codec import dcplane, deblock, framecoder, motion
from shared.codec.errors import CodecError
from shared.codec.framecoder import DcLevels, Grids, PictureParams, RangeState, Yuv
from shared.codec.planes import Planes as Planes  # re-exported: its first home
from shared.codec.planes import check_planes
from shared.codec.rangecoder import finish, min_bytes_read, new_decoder, new_encoder, new_model
from shared.codec.transform import QP_MAX, chroma_qp, dc_unit

MAGIC = b"TV"
VERSION = 1
KIND_I, KIND_P, KIND_B = framecoder.KIND_I, framecoder.KIND_P, framecoder.KIND_B
KIND_NAMES = {KIND_I: "I", KIND_P: "P", KIND_B: "B"}
FLAG_ROI = 1
MAX_SIDE = 8192
_HEAD = struct.Struct(">2sBBIIIBBHHI")
#: Bytes the picture decoder may read past the end of a payload and still accept it (a
#: decode stops as soon as it has read more: its work is bounded by the payload it has).
OVERRUN_SLACK = framecoder.OVERRUN_SLACK
#: Scene cut: the picture's motion-compensated cost over its intra cost above this (the
#: dev clips: 0.1-2.1 within shots, 2.8-3.9 at cuts).
SCENE_CUT = 2.5
#: ... or above 1 and this many times its mean over the last pictures (a sudden change).
SCENE_JUMP = 2.5
#: Above this mean cost ratio over the GOP so far, the GOP closes at half length.
HIGH_MOTION = 1.0
I_OFFSET, B_OFFSET = -3, 2
#: The DC planes' quantiser step in their fine units (4 = one H.264 DC step) and the dead
#: zone of their detail bands (rounding offset, in steps).
DC_STEP = 4
DC_DEADZONE = 0.3
FLAG_DC_PLANES = 2
FLAG_DEBLOCK = 4
#: Scale of the reference lambda (0.5 measured best on the dev clips, `telemed bench lossy`).
LAMBDA_SCALE = 0.5
#: ... and again for B pictures (nothing predicts from them; 2.0 measured ~0.8 BD-rate
#: points better than 1.4 on both clips).
B_LAMBDA = 2.0
#: What a skip costs in the encoder's decisions, bits: more than its one flag, measured
#: best (`telemed bench lossy`): a skipped block's error also propagates to the pictures
#: predicted from it.
SKIP_BIAS = 20.0
#: ... and what an intra macroblock costs in P and B pictures beyond its estimate, bits.
INTRA_BIAS = 0.0


class MissingReference(CodecError):
    """An access unit whose reference picture this decoder does not hold."""


@dataclass(frozen=True)
class Overlay:
    """The ROI both sides know exactly (the lossless layer): masks and samples per plane.

    ``masks`` are (H, W) and twice (H/2, W/2) bool; ``samples`` the planes whose masked
    samples are exact. Macroblocks wholly inside the masks are not coded by the lossy layer.
    """

    masks: tuple[NDArray[np.bool_], NDArray[np.bool_], NDArray[np.bool_]]
    samples: Planes


@dataclass
class AccessUnit:
    """One coded picture: its bytes and, on the encoder side, its reconstruction."""

    data: bytes
    frame: int
    kind: int
    qp: int
    planes: Planes = field(repr=False)
    mb_types: NDArray[np.int64] = field(repr=False)
    mb_map: NDArray[np.int32] = field(repr=False)


def chroma_mask(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The 4:2:0 chroma samples of a luma mask: those whose 2x2 luma touch it."""
    h, w = mask.shape
    m = np.asarray(mask, np.bool_)
    if h % 2 or w % 2:
        m = np.zeros(((h + 1) // 2 * 2, (w + 1) // 2 * 2), np.bool_)
        m[:h, :w] = mask
    # the OR of the four strided quarters: the 2x2 blocks' any(), ~20x faster than a reduce
    return np.asarray(m[0::2, 0::2] | m[1::2, 0::2] | m[0::2, 1::2] | m[1::2, 1::2], np.bool_)


def overlay_for(mask: NDArray[np.bool_], planes: Planes) -> Overlay:
    """An :class:`Overlay` of a luma ROI mask over 4:2:0 ``planes``."""
    c = chroma_mask(mask)
    return Overlay((mask, c, c), planes)


def _pad_to(plane: NDArray[np.uint8], h: int, w: int) -> NDArray[np.uint8]:
    ph, pw = h - plane.shape[0], w - plane.shape[1]
    if ph == 0 and pw == 0:
        return np.ascontiguousarray(plane)
    return np.pad(plane, ((0, ph), (0, pw)), mode="edge")


def roi_map(overlay: Overlay | None, h16: int, w16: int) -> NDArray[np.uint8]:
    """(H/16, W/16) 1 where the macroblock lies wholly inside the ROI (all three planes)."""
    mbh, mbw = h16 // 16, w16 // 16
    if overlay is None:
        return np.zeros((mbh, mbw), np.uint8)
    out = np.ones((mbh, mbw), np.bool_)
    for i, m in enumerate(overlay.masks):
        s = 16 if i == 0 else 8
        full = np.zeros((mbh * s, mbw * s), np.bool_)
        full[: m.shape[0], : m.shape[1]] = m
        out &= full.reshape(mbh, s, mbw, s).all(axis=(1, 3))
    return out.astype(np.uint8)


@dataclass
class _Ref:
    frame: int
    luma: NDArray[np.uint8]  # (4, H16 + 2 PAD, W16 + 2 PAD)
    u: NDArray[np.uint8]
    v: NDArray[np.uint8]
    model: NDArray[np.int32] | None  # the entropy coder's state after this picture


def _make_ref(frame: int, rec: Planes, model: NDArray[np.int32]) -> _Ref:
    return _Ref(
        frame,
        motion.half_planes(motion.pad(rec[0], motion.PAD)),
        motion.pad(rec[1], motion.PADC),
        motion.pad(rec[2], motion.PADC),
        model,
    )


_NO_REF = _Ref(
    -1, np.zeros((4, 1, 1), np.uint8), np.zeros((1, 1), np.uint8), np.zeros((1, 1), np.uint8), None
)
#: An inherited context keeps its probability but restarts its count here, so it adapts
#: to the new picture quickly.
INHERIT_COUNT = 12


def _inherit(model: NDArray[np.int32] | None) -> NDArray[np.int32]:
    """The starting state of a P or B picture's coder: its reference's final state (a
    picture needs its reference anyway, so this adds no dependency), I pictures fresh."""
    if model is None:
        return new_model(framecoder.N_CONTEXTS)
    return np.asarray((model & 0xFFFF) | (np.minimum(model >> 16, INHERIT_COUNT) << 16), np.int32)


class _Picture:
    """What one picture's coding needs besides the references: sizes, DC geometry."""

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = width, height
        self.w16, self.h16 = -(-width // 16) * 16, -(-height // 16) * 16
        self.geo_l = dcplane.geometry(self.h16 // 4, self.w16 // 4)
        self.geo_c = dcplane.geometry(self.h16 // 8, self.w16 // 8)

    def run(
        self,
        kind: int,
        qp: int,
        decode: bool,
        cur: Planes,
        rec: Planes,
        roi: NDArray[np.uint8],
        ref0: _Ref,
        ref1: _Ref,
        dc: list[NDArray[np.int32]] | None,
        model: NDArray[np.int32],
        deblocking: bool,
        data: NDArray[np.uint8] | None = None,
    ) -> tuple[bytes, NDArray[np.int64], int]:
        """Code (or decode into ``rec``) one picture; (payload, MB type counts, overrun).
        ``model`` (the coder's starting state) ends as the final state."""
        grids = Grids.new(self.h16, self.w16)
        stats = np.zeros(framecoder.N_TYPES, np.int64)
        qpc = chroma_qp(qp)
        if decode:
            assert data is not None
            st, buf = new_decoder(data), data
        else:
            st, buf = new_encoder(), np.zeros(4 * self.w16 * self.h16 + 65536, np.uint8)
        dcp = dc is not None
        if dc is None:
            dc = self.empty_dc()
        par = PictureParams(
            qp, qpc, dcp, DC_STEP, self.geo_l, self.geo_c, lagrangian(kind, qp), SKIP_BIAS,
            INTRA_BIAS, dc_unit(qp), dc_unit(qpc),
        )  # fmt: skip
        framecoder.code_picture(
            kind, decode, par, Yuv(*cur), Yuv(*rec), roi, Yuv(ref0.luma, ref0.u, ref0.v),
            Yuv(ref1.luma, ref1.u, ref1.v), DcLevels(*dc), grids, RangeState(st, buf, model),
            stats,
        )  # fmt: skip
        if decode and st[3] > OVERRUN_SLACK:
            return b"", stats, int(st[3])  # stopped early, refused: nothing to deblock
        if deblocking:
            deblock.deblock(
                rec[0], rec[1], rec[2], grids.mbt, grids.nzl, grids.mvg, grids.hasg, qp, qpc
            )
        self.last_map = grids.mbt
        if decode:
            return b"", stats, int(st[3])
        n = finish(st, buf)
        if n > buf.size:
            raise CodecError("internal: a picture overflowed its buffer")
        return buf[:n].tobytes(), stats, 0

    def dc_levels(self, cur: Planes, qp: int) -> list[NDArray[np.int32]]:
        """The I picture's DC planes, quantised in the wavelet domain (zerotree quantisation).

        Per 4x4 block and plane the DC value ``round(16 x sum / unit)`` (a quarter of
        H.264's DC step), transformed by the 5/3 wavelet; the detail bands quantised with
        step :data:`DC_STEP` (one H.264 DC step) and a dead zone, the low band kept at the
        fine step.
        """
        out = []
        for i, p in enumerate(cur):
            unit = dc_unit(qp if i == 0 else chroma_qp(qp))
            h, w = p.shape
            s = p.reshape(h // 4, 4, w // 4, 4).astype(np.int64).sum(axis=(1, 3))
            c = ((16 * s + unit // 2) // unit).astype(np.int32)
            geo = self.geo_l if i == 0 else self.geo_c
            dcplane.wavelet(c, geo, False)
            hl, wl = geo[-1]
            q = np.sign(c) * ((np.abs(c) + int(DC_STEP * DC_DEADZONE)) // DC_STEP)
            q[:hl, :wl] = c[:hl, :wl]  # the low band (a few dozen values) at the fine step
            out.append(q.astype(np.int32))
        return out

    def empty_dc(self) -> list[NDArray[np.int32]]:
        h, w = self.h16, self.w16
        return [
            np.zeros((h // 4, w // 4), np.int32),
            np.zeros((h // 8, w // 8), np.int32),
            np.zeros((h // 8, w // 8), np.int32),
        ]

    def prefill(self, overlay: Overlay | None, roi: NDArray[np.uint8]) -> Planes:
        """Reconstruction planes holding the exact samples of the ROI macroblocks."""
        rec = [
            np.zeros((self.h16, self.w16), np.uint8),
            np.zeros((self.h16 // 2, self.w16 // 2), np.uint8),
            np.zeros((self.h16 // 2, self.w16 // 2), np.uint8),
        ]
        if overlay is not None and roi.any():
            for i in range(3):
                s = 16 if i == 0 else 8
                m = np.kron(roi, np.ones((s, s), np.uint8)).astype(np.bool_)
                src = _pad_to(overlay.samples[i], *rec[i].shape)
                rec[i][m] = src[m]
        return rec

    def finish(self, rec: Planes, overlay: Overlay | None) -> Planes:
        """Put the exact ROI samples in (they are what both sides reference)."""
        if overlay is not None:
            for i in range(3):
                m = overlay.masks[i]
                h, w = m.shape
                rec[i][:h, :w][m] = overlay.samples[i][m]
        return rec

    def crop(self, rec: Planes) -> Planes:
        h, w = self.height, self.width
        return [
            rec[0][:h, :w].copy(),
            rec[1][: h // 2, : w // 2].copy(),
            rec[2][: h // 2, : w // 2].copy(),
        ]


def lagrangian(kind: int, qp: int) -> float:
    """The encoder's rate-distortion trade-off (SSD per bit): H.264's reference lambda
    ``0.85 * 2 ** ((QP - 12) / 3)``, scaled by :data:`LAMBDA_SCALE` and :data:`B_LAMBDA` for B."""
    lam = LAMBDA_SCALE * 0.85 * 2.0 ** ((qp - 12) / 3.0)
    return float(lam * (B_LAMBDA if kind == KIND_B else 1.0))


def _pack_header(
    kind: int, frame: int, ref0: int, ref1: int, qp: int, width: int, height: int,
    roi: NDArray[np.uint8], payload: bytes, dc_planes: bool, deblocked: bool,
) -> bytes:  # fmt: skip
    flags = (FLAG_ROI if roi.any() else 0) | (FLAG_DC_PLANES if dc_planes else 0)
    flags |= FLAG_DEBLOCK if deblocked else 0
    head = _HEAD.pack(
        MAGIC, VERSION, kind, frame, ref0, ref1, qp, flags, width, height, len(payload)
    )
    if flags & FLAG_ROI:
        packed = zlib.compress(np.packbits(roi.ravel()).tobytes(), 9)
        head += struct.pack(">H", len(packed)) + packed
    body = head + payload
    return body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)


@dataclass(frozen=True)
class UnitHeader:
    """The parsed header of an access unit."""

    kind: int
    frame: int
    ref0: int
    ref1: int
    qp: int
    width: int
    height: int
    roi: NDArray[np.uint8]
    dc_planes: bool
    deblocked: bool
    payload: bytes


def parse_unit(data: bytes) -> UnitHeader:
    """Check and split an access unit.

    Raises
    ------
    CodecError
        Not an access unit of ours, an unsupported version, impossible fields, truncation or
        a checksum mismatch (the message says which).
    """
    if not isinstance(data, bytes | bytearray | memoryview):
        raise CodecError("an access unit must be bytes")
    data = bytes(data)
    if len(data) < _HEAD.size + 4:
        raise CodecError(
            f"truncated access unit: {len(data)} bytes, the header alone is {_HEAD.size + 4}"
        )
    magic, version, kind, frame, ref0, ref1, qp, flags, w, h, n = _HEAD.unpack_from(data)
    if magic != MAGIC:
        raise CodecError("not a telemed video access unit (bad magic)")
    if version != VERSION:
        raise CodecError(
            f"access unit version {version} is not supported (this decoder reads {VERSION})"
        )
    if kind not in KIND_NAMES:
        raise CodecError(f"unknown picture type {kind}")
    if not (2 <= w <= MAX_SIDE and 2 <= h <= MAX_SIDE) or w % 2 or h % 2:
        raise CodecError(f"picture size {w}x{h} is not even or outside 2..{MAX_SIDE}")
    if qp > QP_MAX:
        raise CodecError(f"QP {qp} is above {QP_MAX}")
    if flags & ~(FLAG_ROI | FLAG_DC_PLANES | FLAG_DEBLOCK) or (
        flags & FLAG_DC_PLANES and kind != KIND_I
    ):
        raise CodecError(f"unknown access unit flags 0x{flags:02x}")
    (crc,) = struct.unpack_from(">I", data, len(data) - 4)
    if zlib.crc32(data[:-4]) & 0xFFFFFFFF != crc:
        raise CodecError("corrupt access unit: checksum mismatch (damaged or truncated)")
    pos = _HEAD.size
    mbh, mbw = -(-h // 16), -(-w // 16)
    roi = np.zeros((mbh, mbw), np.uint8)
    if flags & FLAG_ROI:
        if pos + 2 > len(data) - 4:
            raise CodecError("truncated access unit: the ROI map is missing")
        (m,) = struct.unpack_from(">H", data, pos)
        pos += 2
        if pos + m > len(data) - 4:
            raise CodecError("truncated access unit: the ROI map is cut short")
        try:
            raw = zlib.decompressobj().decompress(data[pos : pos + m], (mbh * mbw + 7) // 8 + 1)
        except zlib.error as exc:
            raise CodecError(f"corrupt access unit: ROI map: {exc}") from None
        if len(raw) != (mbh * mbw + 7) // 8:
            raise CodecError("corrupt access unit: the ROI map has the wrong size")
        roi = np.unpackbits(np.frombuffer(raw, np.uint8))[: mbh * mbw].reshape(mbh, mbw).copy()
        pos += m
    if pos + n != len(data) - 4:
        raise CodecError(
            f"corrupt access unit: payload length {n} does not match "
            f"the {len(data) - 4 - pos} bytes present"
        )
    if kind == KIND_I:
        coded = mbh * mbw - int(np.count_nonzero(roi))
        decisions = coded * framecoder.I_MB_MIN_DECISIONS
        floor = min_bytes_read(decisions, framecoder.N_CONTEXTS) - OVERRUN_SLACK
        if n < floor:
            raise CodecError(
                f"truncated access unit: an I picture of {w}x{h} with {coded} coded "
                f"macroblocks needs at least {floor} payload bytes, it has {n}"
            )
    return UnitHeader(
        kind,
        frame,
        ref0,
        ref1,
        qp,
        w,
        h,
        roi,
        bool(flags & FLAG_DC_PLANES),
        bool(flags & FLAG_DEBLOCK),
        data[pos : pos + n],
    )


@dataclass(frozen=True)
class Decoded:
    """A decoded picture (display number ``frame``; planes cropped to the picture size)."""

    frame: int
    kind: int
    planes: Planes


class SeedDecoder:
    """Decode access units in coding order; holds the two latest I/P pictures."""

    def __init__(self, max_pixels: int = 1 << 25) -> None:
        self.max_pixels = max_pixels
        #: Macroblocks the last :meth:`decode` got through (its work: a damaged payload
        #: stops the decode where it runs out, so this is bounded by the payload's length).
        self.macroblocks = 0
        self._refs: dict[int, _Ref] = {}
        self._pictures: dict[tuple[int, int], _Picture] = {}

    def decode(self, data: bytes, overlay: Overlay | None = None) -> Decoded:
        """Decode one access unit.

        Raises
        ------
        CodecError
            A damaged unit (nothing changes: the next unit decodes as if this one never came).
        MissingReference
            The unit predicts from a picture this decoder does not have.
        """
        self.macroblocks = 0
        u = parse_unit(data)
        if u.width * u.height > self.max_pixels:
            raise CodecError(f"picture {u.width}x{u.height} exceeds the decoder's limit")
        pic = self._pictures.get((u.width, u.height))
        if pic is None:
            pic = self._pictures[(u.width, u.height)] = _Picture(u.width, u.height)
        if u.roi.shape != (pic.h16 // 16, pic.w16 // 16):
            raise CodecError("corrupt access unit: ROI map size")
        if u.roi.any() and overlay is None:
            raise CodecError("this access unit has an ROI: decode it with its lossless layer")
        ref0 = ref1 = _NO_REF
        if u.kind != KIND_I:
            ref0 = self._ref(u.ref0, pic)
        if u.kind == KIND_B:
            ref1 = self._ref(u.ref1, pic)
        if overlay is not None:
            for m, p, s in zip(overlay.masks, overlay.samples, (1, 2, 2), strict=True):
                want = (u.height // s, u.width // s)
                if m.shape != want or p.shape != want:
                    raise CodecError("the ROI layer's size does not match the picture")
        rec = pic.prefill(overlay, u.roi)
        dc = pic.empty_dc() if u.dc_planes else None
        payload = np.frombuffer(u.payload, np.uint8).copy()
        model = _inherit(ref1.model if u.kind == KIND_B else ref0.model)
        _, stats, overrun = pic.run(
            u.kind, u.qp, True, rec, rec, u.roi, ref0, ref1, dc, model, u.deblocked, payload
        )
        self.macroblocks = int(stats.sum())
        if overrun >= 1 << 20:
            raise CodecError("corrupt access unit: a coded value is out of range")
        if overrun > OVERRUN_SLACK:
            raise CodecError("corrupt access unit: the payload ends before the picture does")
        rec = pic.finish(rec, overlay)
        if u.kind != KIND_B:
            self._keep(u.frame, rec, u.kind, model)
        return Decoded(u.frame, u.kind, pic.crop(rec))

    def _keep(self, frame: int, rec: Planes, kind: int, model: NDArray[np.int32]) -> None:
        """Hold the two latest I/P pictures (a new stream's I picture drops the old)."""
        if kind == KIND_I and any(f >= frame for f in self._refs):
            self._refs = {}
        self._refs[frame] = _make_ref(frame, rec, model)
        while len(self._refs) > 2:
            del self._refs[next(iter(self._refs))]

    def _ref(self, frame: int, pic: _Picture) -> _Ref:
        ref = self._refs.get(frame)
        if ref is None:
            raise MissingReference(f"picture {frame} is referenced but was not decoded")
        if (
            ref.luma.shape[1] != pic.h16 + 2 * motion.PAD
            or ref.luma.shape[2] != pic.w16 + 2 * motion.PAD
        ):
            raise MissingReference(f"picture {frame} has another size than this unit")
        return ref


class RateControl:
    """QP from a target bit rate.

    A model per picture type, ``bits = C * 2 ** (-QP / 6)`` (the bits halve per 6 QP),
    learnt from the pictures coded (exponential average of ``C``); the next stream QP is
    the one whose expected bits per picture, over the recent mix of I, P and B pictures at
    their QP offsets, meet the target corrected by the bits over or under spent so far
    (repaid over about a second). At most 3 QP of change per picture, within
    ``[qp_min, qp_max]``.
    """

    def __init__(
        self, bitrate: float, fps: float, qp: int = 30, qp_min: int = 12, qp_max: int = 51
    ) -> None:  # fmt: skip
        if bitrate <= 0 or fps <= 0:
            raise CodecError("the target bit rate and the frame rate must be positive")
        self.target = bitrate / fps
        self.fps = fps
        self.qp = float(qp)
        self.qp_min, self.qp_max = qp_min, qp_max
        self._c: dict[int, float] = {}
        self._kinds: list[int] = []
        self._debt = 0.0

    def update(self, bits: int, kind: int = KIND_P, qp: int | None = None) -> None:
        """Account one coded picture of ``bits``, of ``kind``, coded at ``qp``."""
        q = self.qp if qp is None else qp
        c = bits * 2.0 ** (q / 6.0)
        self._c[kind] = c if kind not in self._c else 0.6 * self._c[kind] + 0.4 * c
        self._kinds = (self._kinds + [kind])[-50:]
        self._debt += bits - self.target
        want = self.target - self._debt / max(self.fps, 1.0)
        want = min(max(want, 0.3 * self.target), 3.0 * self.target)
        offsets = {KIND_I: I_OFFSET, KIND_P: 0, KIND_B: B_OFFSET}
        expected = 0.0
        for k in set(self._kinds):
            share = self._kinds.count(k) / len(self._kinds)
            ck = self._c.get(k, self._c[kind])
            expected += share * ck * 2.0 ** (-offsets[k] / 6.0)
        ideal = 6.0 * math.log2(max(expected, 1e-9) / want)
        step = max(min(ideal - self.qp, 3.0), -3.0)
        self.qp = min(max(self.qp + step, self.qp_min), self.qp_max)

    @property
    def current(self) -> int:
        return int(round(self.qp))


def _motion_ratio(prev: NDArray[np.uint8], cur: NDArray[np.uint8]) -> float:
    """Motion-compensated cost over intra cost on quarter-size luma (1: as bad as intra)."""
    a = cv2.resize(
        prev, (prev.shape[1] // 4, prev.shape[0] // 4), interpolation=cv2.INTER_AREA
    ).astype(np.int16)
    b = cv2.resize(
        cur, (cur.shape[1] // 4, cur.shape[0] // 4), interpolation=cv2.INTER_AREA
    ).astype(np.int16)
    r = 3
    h, w = b.shape
    if h <= 2 * r + 8 or w <= 2 * r + 8:
        return 0.0
    core = b[r : h - r, r : w - r]
    bh, bw = core.shape[0] // 8, core.shape[1] // 8
    core = core[: bh * 8, : bw * 8]
    best = None
    for dy in range(-r, r + 1):
        for dx in range(-r, r + 1):
            sh = a[r + dy : r + dy + bh * 8, r + dx : r + dx + bw * 8]
            cost = np.abs(core - sh).reshape(bh, 8, bw, 8).sum(axis=(1, 3))
            best = cost if best is None else np.minimum(best, cost)
    blur = cv2.blur(b, (3, 3))[r : r + bh * 8, r : r + bw * 8]
    intra = np.abs(core - blur).reshape(bh, 8, bw, 8).sum(axis=(1, 3)) + 8 * 64 // 16
    assert best is not None
    return float(np.minimum(best, 4 * intra).sum() / intra.sum())


class SeedEncoder:
    """Encode 4:2:0 pictures in display order; access units come out in coding order.

    Parameters
    ----------
    width, height : int
        Picture size, samples (even).
    qp : int
        Stream QP (P pictures), 0..51; the start QP under rate control.
    gop : int
        Longest GOP, pictures.
    bframes : int
        B pictures between anchors (the seed: 2).
    bitrate, fps : float
        Target bit/s (``None``: constant QP) and the frame rate it refers to.
    """

    def __init__(
        self, width: int, height: int, qp: int = 27, gop: int = 50, bframes: int = 2,
        bitrate: float | None = None, fps: float = 30.0, dc_mode: str = "block",
        deblocking: bool = True,
    ) -> None:  # fmt: skip
        if width % 2 or height % 2 or not (2 <= width <= MAX_SIDE and 2 <= height <= MAX_SIDE):
            raise CodecError(f"picture size {width}x{height} must be even and within 2..{MAX_SIDE}")
        if not 0 <= qp <= QP_MAX:
            raise CodecError(f"QP must be within 0..{QP_MAX}, not {qp}")
        if gop < 1 or not 0 <= bframes <= 7:
            raise CodecError("the GOP must be >= 1 picture and B pictures 0..7")
        if dc_mode not in ("plane", "block"):
            raise CodecError(f"dc_mode is plane or block, not {dc_mode!r}")
        self.dc_mode = dc_mode
        self.deblocking = deblocking
        self.pic = _Picture(width, height)
        self.qp, self.gop, self.bframes = qp, gop, bframes
        self.rate = RateControl(bitrate, fps, qp) if bitrate is not None else None
        self._pending: list[tuple[int, Planes, Overlay | None]] = []
        self._frame = 0
        self._since_key = 0
        self._ratios: list[float] = []  # this GOP's motion
        self._history: list[float] = []  # the last pictures' motion
        self._last_luma: NDArray[np.uint8] | None = None
        self._anchor: _Ref | None = None
        self._key_request = False

    def request_key(self) -> None:
        """Code the next picture as I (a receiver lost a picture: its PLI)."""
        self._key_request = True

    def encode(self, planes: Planes, overlay: Overlay | None = None) -> list[AccessUnit]:
        """Take the next picture (Y (H, W), Cb and Cr (H/2, W/2) uint8); return the units
        that are ready (B pictures wait for their future anchor)."""
        check_planes(planes, self.pic.width, self.pic.height)
        planes = [np.ascontiguousarray(p, dtype=np.uint8) for p in planes]
        frame = self._frame
        self._frame += 1
        cut = False
        if self._last_luma is not None:
            ratio = _motion_ratio(self._last_luma, planes[0])
            recent = self._history[-4:]
            jump = bool(recent) and ratio > 1.0 and ratio > SCENE_JUMP * sum(recent) / len(recent)
            cut = ratio > SCENE_CUT or jump
            self._ratios.append(ratio)
            self._history = (self._history + [ratio])[-4:]
        self._last_luma = planes[0]
        out: list[AccessUnit] = []
        if self._anchor is None or cut or self._key_request or self._gop_over():
            out += self._drain()
            out.append(self._code(KIND_I, frame, planes, overlay))
            self._key_request = False
            return out
        self._pending.append((frame, planes, overlay))
        if len(self._pending) > self.bframes:
            out += self._drain()
        return out

    def flush(self) -> list[AccessUnit]:
        """Code what is still waiting (the last pictures)."""
        return self._drain()

    def _gop_over(self) -> bool:
        limit = self.gop
        if self._ratios and sum(self._ratios) / len(self._ratios) > HIGH_MOTION:
            limit = max(self.gop // 2, 1)
        return self._since_key + len(self._pending) >= limit

    def _drain(self) -> list[AccessUnit]:
        if not self._pending:
            return []
        frame, planes, overlay = self._pending[-1]
        bs = self._pending[:-1]
        self._since_key += len(self._pending)
        self._pending = []
        past = self._anchor
        out = [self._code(KIND_P, frame, planes, overlay)]
        future = self._anchor
        for f, p, o in bs:
            out.append(self._code(KIND_B, f, p, o, past, future))
        return out

    def _code(
        self, kind: int, frame: int, planes: Planes, overlay: Overlay | None,
        past: _Ref | None = None, future: _Ref | None = None,
    ) -> AccessUnit:  # fmt: skip
        pic = self.pic
        base = self.rate.current if self.rate is not None else self.qp
        qp = min(
            max(base + (I_OFFSET if kind == KIND_I else B_OFFSET if kind == KIND_B else 0), 0),
            QP_MAX,
        )
        cur = [
            _pad_to(p, s[0], s[1])
            for p, s in zip(
                planes,
                [(pic.h16, pic.w16), (pic.h16 // 2, pic.w16 // 2), (pic.h16 // 2, pic.w16 // 2)],
                strict=True,
            )
        ]
        roi = roi_map(overlay, pic.h16, pic.w16)
        rec = pic.prefill(overlay, roi)
        if kind == KIND_I:
            ref0 = ref1 = _NO_REF
            dc = pic.dc_levels(cur, qp) if self.dc_mode == "plane" else None
        elif kind == KIND_P:
            assert self._anchor is not None
            ref0, ref1 = self._anchor, _NO_REF
            dc = None
        else:
            assert past is not None and future is not None
            ref0, ref1 = past, future
            dc = None
        model = _inherit(ref1.model if kind == KIND_B else ref0.model)
        payload, stats, _ = pic.run(
            kind, qp, False, cur, rec, roi, ref0, ref1, dc, model, self.deblocking
        )
        rec = pic.finish(rec, overlay)
        data = _pack_header(
            kind,
            frame,
            max(ref0.frame, 0),
            max(ref1.frame, 0),
            qp,
            pic.width,
            pic.height,
            roi,
            payload,
            dc is not None,
            self.deblocking,
        )
        if kind != KIND_B:
            self._anchor = _make_ref(frame, rec, model)
            if kind == KIND_I:
                self._since_key = 1
                self._ratios = []
        if self.rate is not None:
            self.rate.update(8 * len(data), kind, qp)
        return AccessUnit(data, frame, kind, qp, pic.crop(rec), stats, pic.last_map.copy())


def display_order(units: Iterator[Decoded] | list[Decoded]) -> list[Decoded]:
    """Decoded pictures sorted by display number."""
    return sorted(units, key=lambda d: d.frame)
