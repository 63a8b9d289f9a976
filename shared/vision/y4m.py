"""YUV4MPEG2 (``.y4m``) reading and writing, 8-bit, for the de-interlacing command.

Stream header ``YUV4MPEG2 W<w> H<h> F<n>:<d> [I<p|t|b|m>] [A<n>:<d>] [C<space>] [X...]``,
then per frame ``FRAME[ params]\\n`` and the planes. Colour spaces read: ``420jpeg``,
``420mpeg2``, ``420paldv``, ``420`` (4:2:0, chroma (h/2 rounded up) x (w/2 rounded up)),
``444`` and ``mono``; 4:2:0 is the default when ``C`` is absent. Everything malformed is a
:class:`Y4MError` naming the problem, checked before any large allocation.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, replace
from typing import BinaryIO

import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError

MAGIC = b"YUV4MPEG2"
MAX_HEADER = 4096
MAX_SIDE = 16384
SUBSAMPLING = {"420jpeg": 2, "420mpeg2": 2, "420paldv": 2, "420": 2, "444": 1, "mono": 0}

Plane = NDArray[np.uint8]


class Y4MError(InputError):
    """A y4m stream that is not valid or not supported."""


@dataclass(frozen=True)
class Y4MHeader:
    width: int
    height: int
    rate: tuple[int, int]
    interlacing: str  # p, t, b, m or ? (absent)
    aspect: tuple[int, int]
    colourspace: str
    extra: tuple[str, ...] = ()

    @property
    def planes(self) -> list[tuple[int, int]]:
        """(height, width) of each plane."""
        sub = SUBSAMPLING[self.colourspace]
        if sub == 0:
            return [(self.height, self.width)]
        ch, cw = -(-self.height // sub), -(-self.width // sub)
        return [(self.height, self.width), (ch, cw), (ch, cw)]

    @property
    def frame_bytes(self) -> int:
        return sum(h * w for h, w in self.planes)

    def encode(self) -> bytes:
        parts = [f"W{self.width}", f"H{self.height}", f"F{self.rate[0]}:{self.rate[1]}"]
        if self.interlacing != "?":
            parts.append(f"I{self.interlacing}")
        parts.append(f"A{self.aspect[0]}:{self.aspect[1]}")
        parts.append(f"C{self.colourspace}")
        parts.extend(self.extra)
        return MAGIC + b" " + " ".join(parts).encode("ascii") + b"\n"


def _ratio(token: str, what: str) -> tuple[int, int]:
    num, sep, den = token.partition(":")
    if not sep or not num.isdigit() or not den.isdigit():
        raise Y4MError(f"y4m {what} {token!r} is not N:D")
    return int(num), int(den)


def parse_header(line: bytes) -> Y4MHeader:
    """Parse the stream header line (without its newline)."""
    if not line.startswith(MAGIC + b" ") and line != MAGIC:
        raise Y4MError("not a y4m stream: missing YUV4MPEG2 signature")
    try:
        tokens = line[len(MAGIC) :].decode("ascii").split()
    except UnicodeDecodeError as exc:
        raise Y4MError("y4m header is not ASCII") from exc
    fields: dict[str, str] = {}
    extra = []
    for tok in tokens:
        if tok[0] == "X":
            extra.append(tok)
        elif tok[0] in "WHFIAC" and tok[0] not in fields:
            fields[tok[0]] = tok[1:]
        else:
            raise Y4MError(f"y4m header has an unknown or repeated field {tok[:20]!r}")
    for key in "WH":
        if key not in fields or not fields[key].isdigit():
            raise Y4MError(f"y4m header lacks a valid {key} (width/height)")
    width, height = int(fields["W"]), int(fields["H"])
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        raise Y4MError(f"y4m frame size {width}x{height} is outside 1..{MAX_SIDE}")
    rate = _ratio(fields.get("F", "25:1"), "frame rate")
    if rate[0] == 0 or rate[1] == 0:
        raise Y4MError("y4m frame rate must be positive")
    interlacing = fields.get("I", "?")
    if interlacing not in ("p", "t", "b", "m", "?"):
        raise Y4MError(f"y4m interlacing I{interlacing} is not p, t, b or m")
    colour = fields.get("C", "420jpeg").split(":")[0]
    if colour not in SUBSAMPLING:
        raise Y4MError(
            f"y4m colour space C{colour} is not supported (8-bit {', '.join(SUBSAMPLING)})"
        )
    aspect = _ratio(fields.get("A", "0:0"), "aspect ratio")
    return Y4MHeader(width, height, rate, interlacing, aspect, colour, tuple(extra))


def _readline(stream: BinaryIO, what: str) -> bytes | None:
    line = stream.readline(MAX_HEADER + 1)
    if not line:
        return None
    if not line.endswith(b"\n"):
        raise Y4MError(f"y4m {what} line is truncated or longer than {MAX_HEADER} bytes")
    return line[:-1]


def read(stream: BinaryIO) -> tuple[Y4MHeader, Iterator[list[Plane]]]:
    """The header and an iterator over frames (lists of planes, Y first)."""
    first = _readline(stream, "header")
    if first is None:
        raise Y4MError("empty input: not a y4m stream")
    header = parse_header(first)

    def frames() -> Iterator[list[Plane]]:
        index = 0
        while True:
            tag = _readline(stream, "FRAME")
            if tag is None:
                return
            if not (tag == b"FRAME" or tag.startswith(b"FRAME ")):
                raise Y4MError(f"y4m frame {index} does not start with FRAME")
            data = stream.read(header.frame_bytes)
            if len(data) != header.frame_bytes:
                raise Y4MError(
                    f"y4m frame {index} is truncated: {len(data)} of {header.frame_bytes} bytes"
                )
            buf = np.frombuffer(data, dtype=np.uint8)
            planes, offset = [], 0
            for h, w in header.planes:
                planes.append(buf[offset : offset + h * w].reshape(h, w))
                offset += h * w
            yield planes
            index += 1

    return header, frames()


def write_header(stream: BinaryIO, header: Y4MHeader) -> None:
    stream.write(header.encode())


def write_frame(stream: BinaryIO, header: Y4MHeader, planes: list[Plane]) -> None:
    shapes = [p.shape for p in planes]
    if shapes != header.planes:
        raise Y4MError(f"frame planes {shapes} do not match the header's {header.planes}")
    stream.write(b"FRAME\n")
    for p in planes:
        stream.write(np.ascontiguousarray(p, dtype=np.uint8).tobytes())


def progressive_header(header: Y4MHeader) -> Y4MHeader:
    """The header of the de-interlaced stream: twice the rate, progressive."""
    return replace(header, rate=(header.rate[0] * 2, header.rate[1]), interlacing="p")
