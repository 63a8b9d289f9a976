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
