"""Stream files of composite units (``.tmv``), their decoding with concealment, and the
export of a visit to MP4 or Matroska (libx264 through PyAV) that any player opens.

``.tmv`` layout (big-endian): magic "TMVS" | version u8 | codec u8 | width u16 | height u16
| rate numerator u32 | denominator u32, then per unit: length u32 + the unit's bytes.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import BinaryIO

import numpy as np

from shared.codec.composite import CODECS, CompositeDecoder
from shared.codec.errors import CodecError
from shared.codec.planes import Planes

MAGIC = b"TMVS"
VERSION = 1
_HEAD = struct.Struct(">4sBBHHII")
#: Largest unit a reader accepts (a corrupt length cannot make it allocate more).
MAX_UNIT = 64 << 20


@dataclass(frozen=True)
class StreamInfo:
    """What a ``.tmv`` file's header says."""

    codec: str
    width: int
    height: int
    rate: tuple[int, int]


def write_header(out: BinaryIO, info: StreamInfo) -> None:
    out.write(_HEAD.pack(MAGIC, VERSION, CODECS[info.codec], info.width, info.height, *info.rate))


def write_unit(out: BinaryIO, unit: bytes) -> None:
    out.write(struct.pack(">I", len(unit)) + unit)


def read(stream: BinaryIO) -> tuple[StreamInfo, Iterator[bytes | CodecError]]:
    """The header and the units of a ``.tmv`` file (a damaged tail comes out as an error)."""
    head = stream.read(_HEAD.size)
    if len(head) < _HEAD.size:
        raise CodecError("not a telemed stream file: too short for its header")
    magic, version, codec, w, h, num, den = _HEAD.unpack(head)
    if magic != MAGIC:
        raise CodecError("not a telemed stream file (bad magic)")
    if version != VERSION:
        raise CodecError(
            f"stream file version {version} is not supported (this reader reads {VERSION})"
        )
    names = {v: k for k, v in CODECS.items()}
    if codec not in names or not (2 <= w <= 8192 and 2 <= h <= 8192) or num == 0 or den == 0:
        raise CodecError("corrupt stream file header (codec, size or frame rate)")
    info = StreamInfo(names[codec], w, h, (num, den))

    def units() -> Iterator[bytes | CodecError]:
        while True:
            raw = stream.read(4)
            if not raw:
                return
            if len(raw) < 4:
                yield CodecError("truncated stream file: a unit length is cut short")
                return
            (n,) = struct.unpack(">I", raw)
            if n > MAX_UNIT:
                yield CodecError(f"corrupt stream file: a unit of {n} bytes")
                return
            data = stream.read(n)
            if len(data) < n:
                yield CodecError("truncated stream file: the last unit is cut short")
                return
            yield data

    return info, units()


@dataclass
class DecodeReport:
    """What decoding a stream file met."""

    frames: int = 0
    errors: int = 0
    concealed: int = 0


def decode_file(path: Path) -> tuple[StreamInfo, list[Planes], DecodeReport]:
    """Decode every unit of ``path``; pictures that do not decode repeat the last good one.

    Errors (damaged units, missing references) are counted, not raised: the decoder goes on
    with the next decodable unit (a key unit at the latest).
    """
    report = DecodeReport()
    got: dict[int, Planes] = {}
    with path.open("rb") as stream:
        info, units = read(stream)
        dec = CompositeDecoder()
        top = -1
        for unit in units:
            if isinstance(unit, CodecError):
                report.errors += 1
                continue
            try:
                frame = dec.decode(unit)
            except CodecError:
                report.errors += 1
                continue
            got[frame.frame] = frame.planes
            top = max(top, frame.frame)
    out: list[Planes] = []
    last: Planes | None = None
    for i in range(top + 1):
        if i in got:
            last = got[i]
        else:
            report.concealed += 1
        if last is None:
            h, w = info.height, info.width
            last = [
                np.zeros((h, w), np.uint8),
                np.full((h // 2, w // 2), 128, np.uint8),
                np.full((h // 2, w // 2), 128, np.uint8),
            ]
        out.append(last)
    report.frames = len(out)
    return info, out, report


def export(pictures: list[Planes], rate: tuple[int, int], dst: Path, crf: int = 18) -> int:
    """Write ``pictures`` as H.264 (High profile, yuv420p) in MP4 (``.mp4``, fast start) or
    Matroska (``.mkv``); returns the file's size in bytes."""
    import av

    from shared.codec.x264 import planes_to_frame

    fmt = {".mp4": "mp4", ".mkv": "matroska"}.get(dst.suffix.lower())
    if fmt is None:
        raise CodecError(f"export writes .mp4 or .mkv, not {dst.suffix!r}")
    if not pictures:
        raise CodecError("nothing to export: the stream holds no pictures")
    tmp = dst.with_name(dst.name + ".part")
    options = {"movflags": "+faststart"} if fmt == "mp4" else {}
    with av.open(str(tmp), "w", format=fmt, options=options) as out:
        s = out.add_stream("libx264", rate=Fraction(*rate))
        s.width, s.height = pictures[0][0].shape[1], pictures[0][0].shape[0]
        s.pix_fmt = "yuv420p"
        s.options = {"crf": str(crf), "preset": "medium", "profile": "high"}
        for i, planes in enumerate(pictures):
            frame = planes_to_frame(planes)
            frame.pts = i
            for packet in s.encode(frame):
                out.mux(packet)
        for packet in s.encode(None):
            out.mux(packet)
    tmp.replace(dst)
    return dst.stat().st_size
