"""FFmpeg's video filters as anchors: gray frames through one filter of libavfilter via PyAV
(the de-interlace and denoise benchmarks)."""

from __future__ import annotations

from fractions import Fraction

import numpy as np

Frames = list[np.ndarray]


def run_filter(frames: Frames, filt: str, args: str | None = None) -> Frames:
    """``frames`` ((H, W) uint8 each) through FFmpeg's filter ``filt`` with ``args`` (its
    option string; None: its defaults), one thread, every frame the filter gives back."""
    import av
    import av.filter

    graph = av.filter.Graph()
    graph.threads = 1
    h, w = frames[0].shape
    src = graph.add_buffer(width=w, height=h, format="gray", time_base=Fraction(1, 25))
    node = graph.add(filt, args) if args else graph.add(filt)
    sink = graph.add("buffersink")
    src.link_to(node)
    node.link_to(sink)
    graph.configure()
    out: Frames = []

    def drain() -> None:
        while True:
            try:
                frame = sink.pull()
                out.append(np.asarray(frame.to_ndarray(), dtype=np.uint8))  # type: ignore[attr-defined]
            except (av.BlockingIOError, av.EOFError):
                return

    for i, frame in enumerate(frames):
        vf = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="gray")
        vf.pts = i
        src.push(vf)
        drain()
    src.push(None)
    drain()
    return out
