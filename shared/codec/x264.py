"""libx264 through PyAV: the real H.264 encoder beside the seed's coder.

Access units come out in Annex B (start codes), one per frame, with in-band SPS/PPS on key
frames, so every key frame is a point where a receiver can join; a key frame can be forced
(a PLI from the receiver).

Bit rate at run time (:meth:`X264Encoder.set_bitrate`, the robot's rate adaptation): a
constant-quality encoder becomes *capped*: constant rate factor ``qp + 1`` (about the bits
of constant QP ``qp``: Megamind at 720p, ``superfast``, 1,180 kbit/s at CRF 28 against
1,145 at QP 27) under a VBV cap (x264's ``maxrate`` = the target, ``bufsize`` ``vbv_s``
seconds of it), so pictures the link can carry cost what they did and costly ones the cap
(the same clip capped at 0.5 Mbit/s: 545 kbit/s). ABR under a QP floor was the other way
tried: it spent 22 % fewer bits than QP 27 uncapped (the key pictures held at the floor).
libx264 through PyAV cannot move the cap of an open encoder: FFmpeg reconfigures x264 from
the codec context's ``bit_rate`` and ``rc_max_rate``, and PyAV 18 exposes the latter
read-only, while a new ``bit_rate`` under the old cap is mostly spent from the average's
credit (Megamind 720x528: a target lowered from 3 to 0.3 Mbit/s left the rate at 0.45). So a
new target reopens the encoder at the next key picture, regular or forced (a fresh
encoder's first picture is an IDR with its SPS/PPS: no extra key picture, and a decoder
goes on across it); the rate follows within one GOP. Reopening costs ~8 ms at 720p
(``superfast``, Megamind on this loaded 2-core machine: that key picture 16-20 ms against a
regular key picture's 8-12 ms), at most once a GOP (``telemed bench adapt`` over WiMAX: 44
reopenings in 80 camera-seconds).
"""

from __future__ import annotations

from fractions import Fraction

import av
import numpy as np
from numpy.typing import NDArray


class X264Encoder:
    """Encode RGB frames with libx264, one Annex B access unit per frame.

    Parameters
    ----------
    width, height : int
        Frame size, pixels (even).
    fps : float
        Frame rate.
    bitrate : float, optional
        Target bit/s (VBV-constrained ABR: ``maxrate`` the target, ``bufsize`` ``vbv_s``
        seconds of it); with ``None`` constant quality ``crf``, or constant ``qp`` when given.
    preset : str
        x264 preset.
    gop : int
        Frames between key frames.
    vbv_s : float
        The VBV buffer under a bit rate, seconds of it (1: a second's worth).

    Attributes
    ----------
    bitrate : float or None
        The bit rate in force (bit/s; None: constant quality, uncapped).
    restarts : int
        Times the encoder was reopened at a key picture for a new bit rate.
    """

    def __init__(
        self,
        width: int,
        height: int,
        fps: float = 30.0,
        bitrate: float | None = None,
        crf: int = 23,
        preset: str = "veryfast",
        gop: int = 50,
        qp: int | None = None,
        threads: int | None = None,
        vbv_s: float = 1.0,
    ) -> None:
        self.width, self.height, self.gop = width, height, gop
        self._fps = fps
        self._crf, self._preset, self._qp, self._threads = crf, preset, qp, threads
        self.vbv_s = vbv_s
        #: "abr" (a bit rate given), "capped" (constant quality under a cap: set_bitrate on
        #: a constant-quality encoder), or None (constant quality)
        self._rate_mode: str | None = None if bitrate is None else "abr"
        self.bitrate = bitrate
        self._pending: float | None = None
        self._since_key = gop  # the first picture is a key picture
        self.restarts = 0
        self._ctx = self._open(bitrate)
        self._n = 0

    def _open(self, bitrate: float | None) -> av.video.codeccontext.VideoCodecContext:
        ctx = av.CodecContext.create("libx264", "w")
        ctx.width, ctx.height, ctx.pix_fmt = self.width, self.height, "yuv420p"
        ctx.time_base = Fraction(1, 90_000)
        ctx.framerate = Fraction(self._fps).limit_denominator(1001)
        gop = self.gop
        options = {
            "preset": self._preset,
            "tune": "zerolatency",
            "g": str(gop),
            "keyint_min": str(gop),
            "repeat-headers": "1",
            "annexb": "1",
        }
        if bitrate is None:
            options["crf"] = str(self._crf)
            if self._qp is not None:
                options.pop("crf")
                options["qp"] = str(self._qp)
        else:
            # x264's VBV through the codec context's options (fixed once open: see the
            # module docstring)
            options["maxrate"] = str(int(bitrate))
            options["bufsize"] = str(max(1000, int(bitrate * self.vbv_s)))
            if self._rate_mode == "capped":
                options["crf"] = str(self._qp + 1 if self._qp is not None else self._crf)
            else:
                ctx.bit_rate = int(bitrate)
        if self._threads is not None:
            options["threads"] = str(self._threads)
        ctx.options = options
        return ctx

    def set_bitrate(self, bitrate: float) -> None:
        """Take ``bitrate`` (bit/s) from the next key picture on (regular or forced): the
        ABR target of an encoder made with a bit rate, else the cap of a constant-quality
        one (see the module docstring)."""
        if not bitrate > 0:
            raise ValueError(f"bit rate {bitrate} must be positive")
        if self._rate_mode is None:
            self._rate_mode = "capped"
        self._pending = None if bitrate == self.bitrate else float(bitrate)

    @property
    def pending_bitrate(self) -> float | None:
        """A bit rate waiting for the next key picture (bit/s), or None."""
        return self._pending

    def encode(self, rgb: NDArray[np.uint8], key: bool = False) -> tuple[bytes, bool]:
        """One ``(height, width, 3)`` uint8 RGB frame -> (Annex B access unit, is key)."""
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format="yuv420p")
        return self._encode(frame, key)

    def encode_planes(
        self, planes: list[NDArray[np.uint8]], key: bool = False
    ) -> tuple[bytes, bool]:
        """One 4:2:0 picture (Y (H, W), Cb, Cr (H/2, W/2)) -> (Annex B access unit, is key)."""
        return self._encode(planes_to_frame(planes), key)

    def _encode(self, frame: av.VideoFrame, key: bool) -> tuple[bytes, bool]:
        if self._pending is not None and (key or self._since_key >= self.gop):
            # a key picture either way: a fresh encoder at the new rate (nothing is held
            # back at zero latency, so nothing is left in the old one)
            self.bitrate, self._pending = self._pending, None
            self._ctx = self._open(self.bitrate)
            self.restarts += 1
        frame.pts = round(self._n * 90_000 / self._fps)
        if key:
            frame.pict_type = av.video.frame.PictureType.I
        self._n += 1
        packets = self._ctx.encode(frame)
        data = b"".join(bytes(p) for p in packets)
        is_key = any(p.is_keyframe for p in packets)
        self._since_key = 1 if is_key else self._since_key + 1
        return data, is_key


def planes_to_frame(planes: list[NDArray[np.uint8]]) -> av.VideoFrame:
    """A yuv420p :class:`av.VideoFrame` holding 4:2:0 ``planes``."""
    h, w = planes[0].shape
    frame = av.VideoFrame(w, h, "yuv420p")
    for plane, data in zip(frame.planes, planes, strict=True):
        view = np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)  # type: ignore[call-overload]
        view[: data.shape[0], : data.shape[1]] = data
    return frame


def split_i420(yuv: NDArray[np.uint8], h: int, w: int) -> list[NDArray[np.uint8]]:
    """Y, Cb, Cr of a (3H/2, W) I420 buffer (as FFmpeg and OpenCV lay 4:2:0 out)."""
    n = (h // 2) * (w // 2)
    rest = yuv[h:].ravel()
    return [
        yuv[:h].copy(),
        rest[:n].reshape(h // 2, w // 2).copy(),
        rest[n:].reshape(h // 2, w // 2).copy(),
    ]


def frame_to_planes(frame: av.VideoFrame) -> list[NDArray[np.uint8]]:
    """The Y, Cb, Cr planes of a decoded yuv420p frame."""
    yuv = np.asarray(frame.to_ndarray(format="yuv420p"), np.uint8)
    h, w = frame.height, frame.width
    return split_i420(yuv, h, w)


class H264Decoder:
    """FFmpeg's H.264 decoder (through PyAV): Annex B access units in, 4:2:0 planes out."""

    def __init__(self) -> None:
        self._ctx = av.CodecContext.create("h264", "r")

    def decode(self, au: bytes) -> list[NDArray[np.uint8]] | None:
        """Decode one access unit; ``None`` when it gives no picture (damaged, no key yet)."""
        frame = self.decode_frame(au)
        return frame_to_planes(frame) if frame is not None else None

    def decode_frame(self, au: bytes) -> av.VideoFrame | None:
        """As :meth:`decode`, the picture left as FFmpeg's frame (no copy into planes: for a
        unit decoded only as the next one's reference)."""
        try:
            frames = self._ctx.decode(av.Packet(au))
        except av.FFmpegError:
            return None
        return frames[-1] if frames else None
