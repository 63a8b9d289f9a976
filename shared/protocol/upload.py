"""The wire format of a spool upload: units the robot sends again over HTTPS (pure).

A body is a sequence of units, each ``index u32 | flags u8 (bit 0: key) | captured_at f64
(robot clock, Unix seconds) | length u32 | unit``, big-endian.
"""

from __future__ import annotations

import struct

from shared.protocol.errors import MalformedPacket

UNIT_HEAD = struct.Struct(">IBdI")
#: Largest unit accepted, bytes.
MAX_UNIT = 16 << 20
#: (index, unit bytes, key, robot capture time in Unix seconds)
UploadUnit = tuple[int, bytes, bool, float]


def frame_units(units: list[UploadUnit]) -> bytes:
    """The upload body of ``units``."""
    return b"".join(UNIT_HEAD.pack(i, int(k), t, len(d)) + d for i, d, k, t in units)


def parse_units(body: bytes) -> list[UploadUnit]:
    """The units of an upload body; raises :class:`MalformedPacket` on any defect."""
    out: list[UploadUnit] = []
    pos = 0
    while pos < len(body):
        if len(body) - pos < UNIT_HEAD.size:
            raise MalformedPacket("upload-truncated", f"unit header cut at byte {pos}")
        index, flags, captured, length = UNIT_HEAD.unpack_from(body, pos)
        pos += UNIT_HEAD.size
        if length > MAX_UNIT or length > len(body) - pos:
            raise MalformedPacket("upload-length", f"unit {index} claims {length} bytes")
        if flags & ~1 or not 0 < captured < 2**33 or index >= 2**31:
            raise MalformedPacket("upload-header", f"unit {index}: bad flags, index or time")
        out.append((index, body[pos : pos + length], bool(flags & 1), captured))
        pos += length
    return out


class UnitReader:
    """The units of a framed body that arrives in pieces (a streamed answer), as
    :func:`parse_units` reads a whole one.

    Examples
    --------
    >>> reader = UnitReader()
    >>> reader.feed(frame_units([(7, b"abc", True, 1.5)])[:5])
    []
    >>> reader.feed(frame_units([(7, b"abc", True, 1.5)])[5:])
    [(7, b'abc', True, 1.5)]
    >>> reader.close()
    """

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[UploadUnit]:
        """The units completed by ``data``; raises :class:`MalformedPacket` on any defect."""
        self._buf += data
        out: list[UploadUnit] = []
        pos = 0
        buf = self._buf
        while len(buf) - pos >= UNIT_HEAD.size:
            index, flags, captured, length = UNIT_HEAD.unpack_from(buf, pos)
            if length > MAX_UNIT:
                raise MalformedPacket("upload-length", f"unit {index} claims {length} bytes")
            if flags & ~1 or not 0 < captured < 2**33:
                raise MalformedPacket("upload-header", f"unit {index}: bad flags or time")
            end = pos + UNIT_HEAD.size + length
            if end > len(buf):
                break
            out.append((index, bytes(buf[pos + UNIT_HEAD.size : end]), bool(flags & 1), captured))
            pos = end
        del buf[:pos]
        return out

    def close(self) -> None:
        """Raise :class:`MalformedPacket` if a unit was cut off."""
        if self._buf:
            raise MalformedPacket("upload-truncated", f"{len(self._buf)} bytes of a cut unit")
