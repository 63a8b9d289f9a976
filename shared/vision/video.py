"""Reading video files: y4m natively, everything else FFmpeg decodes through PyAV.

Frames come out as y4m planes (Y, then Cb and Cr for 4:2:0), so the rest of the vision code
sees one frame layout whatever the container.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from fractions import Fraction
from pathlib import Path

import numpy as np

from shared.vision import y4m
from shared.vision.y4m import Plane, Y4MError, Y4MHeader


class VideoError(Y4MError):
    """A video file that cannot be opened or decoded."""


@contextmanager
def open_video(path: Path) -> Iterator[tuple[Y4MHeader, Iterator[list[Plane]]]]:
    """Open ``path``; yield its header and an iterator of frames (lists of planes).

    ``.y4m`` is parsed here; other files are decoded by FFmpeg (PyAV) to 4:2:0.

    Raises
    ------
    VideoError
        The file is missing, not a video, or its stream cannot be decoded.
    """
    if not path.is_file():
        raise VideoError(f"cannot read {path}: no such file")
    if path.suffix.lower() == ".y4m":
        with path.open("rb") as stream:
            yield y4m.read(stream)
        return
    import av

    try:
        container = av.open(str(path))
    except (av.FFmpegError, UnicodeDecodeError) as exc:
        raise VideoError(f"cannot open {path} as video: {exc}") from None
    with container:
        if not container.streams.video:
            raise VideoError(f"{path} has no video stream")
        video = container.streams.video[0]
        ctx = video.codec_context
        rate = Fraction(video.average_rate or video.base_rate or 25).limit_denominator(1001)
        header = Y4MHeader(
            width=ctx.width // 2 * 2,
            height=ctx.height // 2 * 2,
            rate=(rate.numerator, rate.denominator),
            interlacing="?",
            aspect=(1, 1),
            colourspace="420jpeg",
        )

        def frames() -> Iterator[list[Plane]]:
            h, w = header.height, header.width
            try:
                for frame in container.decode(video):
                    yuv = np.asarray(
                        frame.to_ndarray(format="yuv420p", width=w, height=h), dtype=np.uint8
                    )
                    yield [
                        np.ascontiguousarray(yuv[:h]),
                        yuv[h : h + h // 4].reshape(h // 2, w // 2),
                        yuv[h + h // 4 :].reshape(h // 2, w // 2),
                    ]
            except av.FFmpegError as exc:
                raise VideoError(f"{path}: cannot decode frame: {exc}") from None

        yield header, frames()


def read_luma(path: Path, limit: int | None = None) -> list[Plane]:
    """The Y planes of the first ``limit`` frames (all when None), (H, W) uint8 each."""
    out: list[Plane] = []
    with open_video(path) as (_, frames):
        for planes in frames:
            out.append(planes[0])
            if limit is not None and len(out) >= limit:
                break
    if not out:
        raise VideoError(f"{path} holds no frames")
    return out
