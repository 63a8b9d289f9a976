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
        Target bit/s (VBV-constrained ABR); with ``None`` constant quality ``crf``.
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
        ctx.options = options
        self._ctx = ctx
        self._fps = fps
        self._n = 0

    def encode(self, rgb: NDArray[np.uint8], key: bool = False) -> tuple[bytes, bool]:
        """One ``(height, width, 3)`` uint8 RGB frame -> (Annex B access unit, is key)."""
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format="yuv420p")
        frame.pts = round(self._n * 90_000 / self._fps)
        if key:
            frame.pict_type = av.video.frame.PictureType.I
        self._n += 1
        packets = self._ctx.encode(frame)
        data = b"".join(bytes(p) for p in packets)
        return data, any(p.is_keyframe for p in packets)
