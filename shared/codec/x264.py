"""libx264 through PyAV: the real H.264 encoder beside the seed's coder.

Access units come out in Annex B (start codes), one per frame, with in-band SPS/PPS on key
frames, so every key frame is a point where a receiver can join; a key frame can be forced
(a PLI from the receiver).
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
        Target bit/s (VBV-constrained ABR); with ``None`` constant quality ``crf``, or
        constant ``qp`` when given.
    preset : str
        x264 preset.
    gop : int
        Frames between key frames.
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
    ) -> None:
        ctx = av.CodecContext.create("libx264", "w")
        ctx.width, ctx.height, ctx.pix_fmt = width, height, "yuv420p"
        ctx.time_base = Fraction(1, 90_000)
        ctx.framerate = Fraction(fps).limit_denominator(1001)
        options = {
            "preset": preset,
            "tune": "zerolatency",
            "g": str(gop),
            "keyint_min": str(gop),
            "repeat-headers": "1",
            "annexb": "1",
        }
        if bitrate is None:
            options["crf"] = str(crf)
        else:
            ctx.bit_rate = int(bitrate)
            options["x264-params"] = (
                f"vbv-maxrate={int(bitrate / 1000)}:vbv-bufsize={int(bitrate / 1000)}"
            )
        if threads is not None:
            options["threads"] = str(threads)
        if qp is not None:
            options.pop("crf", None)
            options["qp"] = str(qp)
        ctx.options = options
        self._ctx = ctx
        self._fps = fps
        self._n = 0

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
        frame.pts = round(self._n * 90_000 / self._fps)
        if key:
            frame.pict_type = av.video.frame.PictureType.I
        self._n += 1
        packets = self._ctx.encode(frame)
        data = b"".join(bytes(p) for p in packets)
        return data, any(p.is_keyframe for p in packets)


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
