"""A camera stream's composite units to an MP4 that any player opens, written as it goes.

:class:`Mp4Stream` decodes composite units in coding order (the exact ROI over the lossy
layer, :class:`~shared.codec.composite.CompositeDecoder`) and encodes the pictures with
libx264 (High profile, yuv420p, CRF 18) into **fragmented MP4** (``frag_keyframe +
empty_moov + default_base_moof``): the header comes first and each fragment follows its
key frame (every two seconds), so the file is written front to back with no seek and
nothing held but the encoder's look-ahead and the fragment being filled;
:meth:`Mp4Stream.take` hands out what was written so far. Any
player that reads MP4 (browsers, VLC, QuickTime, FFmpeg) plays fragmented MP4.

Why not remux the units' H.264 layer without re-encoding: in the composite unit the x264
layer holds the wound's macroblocks flattened to grey (the exact ROI travels in the
lossless layer beside it), so a remux would show a grey patch where the wound is, and
the seed's layer is not H.264 at all. Decoding the composite and encoding once more keeps
the wound as captured (CRF 18: visually lossless; the exact samples stay in the records).

Presentation times come from the manifest's frame indices (``index - first index`` at the
stream's rate), so a dropped frame leaves its gap in time. A unit that does not decode (a
missing reference after a gap) is skipped and counted; decoding resumes at the next key
unit. Bytes in, bytes out; callers run it off their event loop.
"""

from __future__ import annotations

from fractions import Fraction

import av

from shared.codec.composite import CompositeDecoder
from shared.codec.errors import CodecError
from shared.codec.lossy import MissingReference
from shared.codec.x264 import planes_to_frame

MP4_MEDIA_TYPE = "video/mp4"
_FRAGMENTED = {"movflags": "frag_keyframe+empty_moov+default_base_moof"}


class _Sink:
    """A write-only file for PyAV: keeps what is written until taken."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []

    def write(self, data: bytes) -> int:
        self.chunks.append(bytes(data))
        return len(data)

    def flush(self) -> None:
        return None


class Mp4Stream:
    """Composite units in, fragmented MP4 bytes out.

    Parameters
    ----------
    rate : Fraction
        The stream's frame rate.
    crf : int, optional
        libx264's constant quality.
    preset : str, optional
        libx264's preset.
    threads : int, optional
        Encoder threads (0: libx264's choice).
    gop : int, optional
        Frames between key frames, i.e. per fragment (default: two seconds' worth), so a
        fragment's bytes go out every so often and a player seeks to any of them.
    """

    def __init__(
        self, rate: Fraction, crf: int = 18, preset: str = "veryfast", threads: int = 0,
        gop: int | None = None,
    ) -> None:  # fmt: skip
        self.rate = Fraction(rate)
        self.gop = gop or max(1, round(2 * float(self.rate)))
        self._time_base = 1 / self.rate
        self.crf, self.preset, self.threads = crf, preset, threads
        self._sink = _Sink()
        self._out: av.container.OutputContainer | None = None
        self._video: av.VideoStream | None = None
        self._decoder = CompositeDecoder()
        self._first: int | None = None
        self._last_pts = -1
        self.frames = 0
        self.skipped = 0
        self.bytes = 0

    def _open(self, width: int, height: int) -> av.VideoStream:
        out = av.open(self._sink, "w", format="mp4", options=_FRAGMENTED)
        video = out.add_stream("libx264", rate=self.rate)
        video.width, video.height, video.pix_fmt = width, height, "yuv420p"
        video.time_base = self._time_base
        video.options = {"crf": str(self.crf), "preset": self.preset, "profile": "high",
                         "threads": str(self.threads), "g": str(self.gop)}  # fmt: skip
        self._out, self._video = out, video
        return video

    def add(self, index: int, unit: bytes) -> bool:
        """Decode one unit (manifest index ``index``) and encode its picture; ``False``
        when it did not decode (skipped)."""
        try:
            picture = self._decoder.decode(unit)
        except (CodecError, MissingReference):
            self.skipped += 1
            return False
        if self._first is None:
            self._first = index
        pts = index - self._first
        if pts <= self._last_pts:  # not after the last one: cannot be shown in order
            self.skipped += 1
            return False
        h, w = picture.planes[0].shape
        video = self._video or self._open(w, h)
        if (video.width, video.height) != (w, h):
            self.skipped += 1  # a stream does not change size; a unit that does is not shown
            return False
        frame = planes_to_frame(picture.planes)
        # the frames' own time base: the stream's becomes the muxer's once the header is out
        frame.pts, frame.time_base = pts, self._time_base
        assert self._out is not None
        for packet in video.encode(frame):
            self._out.mux(packet)
        self._last_pts = pts
        self.frames += 1
        return True

    def take(self) -> bytes:
        """The MP4 bytes written since the last call."""
        data = b"".join(self._sink.chunks)
        self._sink.chunks.clear()
        self.bytes += len(data)
        return data

    def close(self) -> bytes:
        """Flush the encoder and end the file; the last bytes.

        Raises
        ------
        CodecError
            No unit decoded: there is nothing to export.
        """
        if self._out is None or self._video is None:
            raise CodecError("nothing to export: no unit of the stream decodes to a picture")
        for packet in self._video.encode(None):
            self._out.mux(packet)
        self._out.close()
        return self.take()
