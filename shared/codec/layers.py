"""The lossy layer under the exact ROI: one protocol, the seed's coder and libx264 behind it.

A composite unit (:mod:`shared.codec.composite`) is the exact ROI (the lossless layer) over
a lossy picture of the rest. :class:`LossyLayer` is what the composite asks of the lossy
coder and :class:`LossyLayerDecoder` of its decoder; :func:`open_layer` and
:func:`layer_decoder` make the one a unit's codec byte names. Two implement them:

- :class:`SeedLayer`, the seed's coder (:mod:`shared.codec.lossy`): macroblocks wholly
  inside the ROI are not coded and its references hold the exact ROI samples, so its
  decoder needs every unit's exact layer; B pictures (units come in coding order); constant
  QP or its own rate control, no bit rate set at run time.
- :class:`X264Layer`, libx264 (:mod:`shared.codec.x264`): the ROI's macroblocks flattened
  to grey so they cost next to nothing; one unit per picture, in display order; a bit rate
  cap set at run time (the robot's rate adaptation).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from shared.codec.errors import CodecError
from shared.codec.lossy import (
    KIND_I,
    AccessUnit,
    MissingReference,
    Overlay,
    SeedDecoder,
    SeedEncoder,
    roi_map,
)
from shared.codec.planes import Planes, check_planes

if TYPE_CHECKING:
    from shared.codec.x264 import H264Decoder, X264Encoder

Codec = Literal["seed", "x264"]
CODECS: dict[str, int] = {"seed": 0, "x264": 1}
"""The codec byte of a composite unit, per lossy layer."""


class LayerUnit(NamedTuple):
    """One coded lossy picture: display number, key (a decoder may start here), bytes, and
    the encoder's reconstruction (``None`` for x264, whose reconstruction stays inside
    libx264)."""

    frame: int
    key: bool
    data: bytes
    planes: Planes | None


class LossyLayer(Protocol):
    """The lossy coder of a composite stream (encoder side).

    ``encode`` takes pictures in display order (frame numbers from 0) and returns the units
    now ready, in coding order; ``overlay`` is the picture's exact ROI (or None).
    """

    codec: Codec

    @property
    def bitrate(self) -> float | None:
        """The run-time bit rate cap in force, bit/s (None: none)."""

    @property
    def pending_bitrate(self) -> float | None:
        """A cap waiting for the next key picture, bit/s (None: none)."""

    @property
    def restarts(self) -> int:
        """Times the coder was reopened for a new bit rate."""

    def encode(self, planes: Planes, overlay: Overlay | None) -> list[LayerUnit]: ...

    def flush(self) -> list[LayerUnit]:
        """The units of the pictures still held back."""

    def request_key(self) -> None:
        """Make the next picture a key picture (a receiver lost one)."""

    def set_bitrate(self, bitrate: float, vbv_s: float | None = None) -> bool:
        """Cap the layer at ``bitrate`` bit/s from its next key picture on (``vbv_s``: the
        rate's buffer from then on, seconds of it); False where the layer cannot."""


class LossyLayerDecoder(Protocol):
    """The decoder of a lossy layer; it keeps its references from unit to unit."""

    needs_overlay: bool
    """Its references hold the exact ROI: every unit's exact layer must be decoded."""

    def decode(
        self, data: bytes, frame: int, width: int, height: int, overlay: Overlay | None,
        picture: bool = True,
    ) -> Planes:  # fmt: skip
        """The picture of unit ``frame`` with the exact ROI over it; ``picture=False`` (only
        where not ``needs_overlay``) decodes it as a reference only and returns ``[]``.

        Raises
        ------
        CodecError
            A damaged layer.
        MissingReference
            A reference (or, for x264, a key frame) this decoder did not get.
        """


# ------------------------------------------------------------------------------ seed


class SeedLayer:
    """The seed's coder as the lossy layer."""

    codec: Codec = "seed"
    bitrate = None
    pending_bitrate = None
    restarts = 0

    def __init__(self, encoder: SeedEncoder) -> None:
        self.encoder = encoder

    def encode(self, planes: Planes, overlay: Overlay | None) -> list[LayerUnit]:
        return [_seed_unit(u) for u in self.encoder.encode(planes, overlay)]

    def flush(self) -> list[LayerUnit]:
        return [_seed_unit(u) for u in self.encoder.flush()]

    def request_key(self) -> None:
        self.encoder.request_key()

    def set_bitrate(self, bitrate: float, vbv_s: float | None = None) -> bool:
        return False


def _seed_unit(u: AccessUnit) -> LayerUnit:
    return LayerUnit(u.frame, u.kind == KIND_I, u.data, u.planes)


class SeedLayerDecoder:
    """The seed's decoder as a lossy layer decoder."""

    needs_overlay = True

    def __init__(self) -> None:
        self._dec = SeedDecoder()

    def decode(
        self, data: bytes, frame: int, width: int, height: int, overlay: Overlay | None,
        picture: bool = True,
    ) -> Planes:  # fmt: skip
        pic = self._dec.decode(data, overlay)
        if pic.frame != frame:
            raise CodecError("corrupt composite unit: the layers disagree on the picture")
        return pic.planes


# ------------------------------------------------------------------------------ x264


def roi_fills(roi: NDArray[np.uint8], shapes: list[tuple[int, ...]]) -> list[NDArray[np.bool_]]:
    """Per plane, the samples of the macroblocks wholly inside the ROI (``roi``: the
    macroblock map of :func:`~shared.codec.lossy.roi_map`)."""
    out = []
    for i, shape in enumerate(shapes):
        s = 16 if i == 0 else 8
        m = np.repeat(np.repeat(roi.astype(np.bool_), s, axis=0), s, axis=1)
        out.append(np.ascontiguousarray(m[: shape[0], : shape[1]]))
    return out


def flatten(planes: Planes, fills: list[NDArray[np.bool_]]) -> Planes:
    """Copies of ``planes`` with grey (128) over the samples of ``fills``."""
    out = [p.copy() for p in planes]
    for p, m in zip(out, fills, strict=True):
        p[m] = 128
    return out


class X264Layer:
    """libx264 as the lossy layer (the ROI's macroblocks flattened to grey)."""

    codec: Codec = "x264"

    def __init__(self, encoder: X264Encoder) -> None:
        self.encoder = encoder
        self._frame = 0
        self._key = False
        self._fills: list[NDArray[np.bool_]] | None = None
        self._fills_of: object = None  # the overlay masks ``_fills`` were derived from

    @property
    def bitrate(self) -> float | None:
        return self.encoder.bitrate

    @property
    def pending_bitrate(self) -> float | None:
        return self.encoder.pending_bitrate

    @property
    def restarts(self) -> int:
        return self.encoder.restarts

    @property
    def vbv_s(self) -> float:
        """The VBV buffer under a bit rate, seconds of it."""
        return self.encoder.vbv_s

    def encode(self, planes: Planes, overlay: Overlay | None) -> list[LayerUnit]:
        enc = self.encoder
        check_planes(planes, enc.width, enc.height)
        lossy = planes
        if overlay is not None:
            if self._fills is None or self._fills_of is not overlay.masks:
                h16, w16 = -(-enc.height // 16) * 16, -(-enc.width // 16) * 16
                mbs = roi_map(overlay, h16, w16)
                self._fills = roi_fills(mbs, [np.asarray(p).shape for p in planes])
                self._fills_of = overlay.masks
            lossy = flatten(planes, self._fills)
        au, key = enc.encode_planes(lossy, key=self._key)
        self._key = False
        frame = self._frame
        self._frame += 1
        return [LayerUnit(frame, key, au, None)]

    def flush(self) -> list[LayerUnit]:
        return []

    def request_key(self) -> None:
        self._key = True

    def set_bitrate(self, bitrate: float, vbv_s: float | None = None) -> bool:
        if vbv_s is not None:
            self.encoder.vbv_s = vbv_s
        self.encoder.set_bitrate(bitrate)
        return True


class X264LayerDecoder:
    """FFmpeg's H.264 decoder as a lossy layer decoder (the exact ROI put over its picture)."""

    needs_overlay = False

    def __init__(self) -> None:
        from shared.codec.x264 import H264Decoder

        self._dec: H264Decoder = H264Decoder()

    def decode(
        self, data: bytes, frame: int, width: int, height: int, overlay: Overlay | None,
        picture: bool = True,
    ) -> Planes:  # fmt: skip
        if not picture:
            got = self._dec.decode_frame(data)
            if got is None or (got.height, got.width) != (height, width):
                raise MissingReference(_NO_H264)
            return []
        planes = self._dec.decode(data)
        if planes is None or planes[0].shape != (height, width):
            raise MissingReference(_NO_H264)
        if overlay is not None:
            for p, m, s in zip(planes, overlay.masks, overlay.samples, strict=True):
                p[m] = s[m]
        return planes


_NO_H264 = "the H.264 layer gave no picture (no key frame yet, or damaged)"


# ------------------------------------------------------------------------------ factories


def open_layer(
    codec: str, width: int, height: int, *, qp: int = 27, gop: int = 50, bframes: int = 2,
    bitrate: float | None = None, fps: float = 30.0, preset: str = "veryfast",
) -> LossyLayer:  # fmt: skip
    """The lossy layer ``codec`` ("seed" or "x264") for ``width`` x ``height`` pictures.

    ``qp`` is the constant QP (without ``bitrate``, bit/s); ``gop`` the longest GOP;
    ``bframes`` the seed coder's B pictures; ``preset`` x264's.

    Raises
    ------
    CodecError
        An unknown codec, or a size or setting the coder refuses.
    """
    if codec == "seed":
        return SeedLayer(SeedEncoder(width, height, qp, gop, bframes, bitrate, fps))
    if codec == "x264":
        from shared.codec.x264 import X264Encoder

        if width % 2 or height % 2:
            raise CodecError(f"picture size {width}x{height} must be even")
        return X264Layer(
            X264Encoder(
                width, height, fps, bitrate, preset=preset, gop=gop, qp=None if bitrate else qp
            )
        )
    raise CodecError(f"--codec is seed or x264, not {codec!r}")


def layer_decoder(codec: int) -> LossyLayerDecoder:
    """A decoder for the lossy layer of codec byte ``codec`` (:data:`CODECS`)."""
    if codec == CODECS["seed"]:
        return SeedLayerDecoder()
    if codec == CODECS["x264"]:
        return X264LayerDecoder()
    raise CodecError(f"unknown lossy layer codec {codec}")
