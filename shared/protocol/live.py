"""The live relay's wire format: one robot access unit per WebSocket message, as relayed.

The file server forwards each unit it receives live from a robot to the physicians watching
that stream (``GET /visits/{visit_id}/live/{stream}``, a WebSocket), unchanged: the unit's
bytes are the encoder's exactly (their SHA-256 is the manifest's). Each *binary* message is a
fixed header followed by the unit (big-endian)::

    magic "TL" | version u8 (1) | flags u8 | index u64 | captured_at f64 | relayed_at f64
    | rtp_timestamp u32 | unit bytes ...

``flags`` bit 0: a key unit (a decoder may start here); bit 1: ``rtp_timestamp`` is set.
``index`` is the source frame index (the manifest's); ``captured_at`` the capture time on
the server's clock (Unix seconds; the robot's clock corrected by the control channel's
offset estimate, as the manifest's ``captured_at``); ``relayed_at`` when the server queued
the unit for this viewer (Unix seconds, server clock).

*Text* messages are JSON objects with a ``type``:

=================  =========  =====================================================
type               direction  meaning
=================  =========  =====================================================
``hello``          server     the subscription is open: ``visit_id``, ``stream``
``skipped``        server     this viewer fell behind: ``dropped`` units were never sent
                              to it; the next unit is a key unit
``end``            server     the stream ended (``reason``); the server closes next
``key_frame``      viewer     the viewer lost sync: the relay asks the robot for a key unit
=================  =========  =====================================================

Close codes: :data:`CLOSE_NORMAL` (the stream or visit ended), :data:`CLOSE_GOING_AWAY` (the
server stops), :data:`CLOSE_POLICY` (refused or cut off: not allowed to watch this visit
(any more), with the reason as the close reason), :data:`CLOSE_INVALID` (a stream that does
not exist).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass
from typing import Any

#: First bytes of every binary message.
MAGIC = b"TL"
#: The header's version.
VERSION = 1
FLAG_KEY, FLAG_RTP = 1, 2
_HEAD = struct.Struct(">2sBBQddI")
#: Bytes of the header before the unit.
HEADER_SIZE = _HEAD.size

#: The stream or the visit ended.
CLOSE_NORMAL = 1000
#: The server is shutting down.
CLOSE_GOING_AWAY = 1001
#: Refused, or access withdrawn mid-stream (RFC 6455 "policy violation").
CLOSE_POLICY = 1008
#: No such stream (the private range, 4000 + HTTP 404).
CLOSE_INVALID = 4404

TEXT_TYPES = frozenset({"hello", "skipped", "end", "key_frame"})


class LiveFormatError(ValueError):
    """A message that is not a live unit or live control message of this version."""


@dataclass(frozen=True, slots=True)
class LiveUnit:
    """One relayed access unit.

    Attributes
    ----------
    index : int
        The source frame index (``>= 0``).
    key : bool
        A key unit.
    captured_at : float
        Capture time, Unix seconds on the server's clock.
    relayed_at : float
        When the server queued it for this viewer, Unix seconds on the server's clock.
    rtp_timestamp : int or None
        The unit's RTP timestamp (90 kHz for video), if it came over RTP.
    data : bytes
        The access unit exactly as the robot's encoder produced it.
    """

    index: int
    key: bool
    captured_at: float
    relayed_at: float
    rtp_timestamp: int | None
    data: bytes


def pack_header(
    index: int, key: bool, captured_at: float, relayed_at: float, rtp_timestamp: int | None
) -> bytes:
    """The header of one binary message (the unit follows it).

    Raises
    ------
    ValueError
        ``index`` outside 0 .. 2**64 - 1 or ``rtp_timestamp`` outside 0 .. 2**32 - 1.
    """
    if not 0 <= index < 1 << 64:
        raise ValueError(f"frame index {index} does not fit 64 bits")
    if rtp_timestamp is not None and not 0 <= rtp_timestamp < 1 << 32:
        raise ValueError(f"RTP timestamp {rtp_timestamp} does not fit 32 bits")
    flags = (FLAG_KEY if key else 0) | (FLAG_RTP if rtp_timestamp is not None else 0)
    return _HEAD.pack(MAGIC, VERSION, flags, index, captured_at, relayed_at, rtp_timestamp or 0)


def pack_unit(unit: LiveUnit) -> bytes:
    """One binary message: header and unit."""
    head = pack_header(unit.index, unit.key, unit.captured_at, unit.relayed_at, unit.rtp_timestamp)
    return head + unit.data


def parse_unit(message: bytes) -> LiveUnit:
    """Parse one binary message.

    Raises
    ------
    LiveFormatError
        Shorter than the header, another magic, another version, unknown flags.
    """
    if len(message) < HEADER_SIZE:
        raise LiveFormatError(f"live message truncated: {len(message)} bytes")
    magic, version, flags, index, captured, relayed, rtp = _HEAD.unpack_from(message)
    if magic != MAGIC:
        raise LiveFormatError("not a live unit message (bad magic)")
    if version != VERSION:
        raise LiveFormatError(f"live unit version {version} is not supported (reads {VERSION})")
    if flags & ~(FLAG_KEY | FLAG_RTP):
        raise LiveFormatError(f"unknown live unit flags 0x{flags:02x}")
    return LiveUnit(
        index=int(index),
        key=bool(flags & FLAG_KEY),
        captured_at=float(captured),
        relayed_at=float(relayed),
        rtp_timestamp=int(rtp) if flags & FLAG_RTP else None,
        data=bytes(message[HEADER_SIZE:]),
    )


def text(type_: str, **fields: Any) -> str:
    """One text message (JSON).

    Raises
    ------
    ValueError
        ``type_`` is not one of :data:`TEXT_TYPES`.
    """
    if type_ not in TEXT_TYPES:
        raise ValueError(f"unknown live message type {type_!r}")
    return json.dumps({"type": type_, **fields})


def parse_text(message: str, max_length: int = 4096) -> dict[str, Any]:
    """Parse one text message: a JSON object with a known ``type``.

    Raises
    ------
    LiveFormatError
        Too long, not JSON, not an object, or an unknown type.
    """
    if len(message) > max_length:
        raise LiveFormatError(f"live text message longer than {max_length} characters")
    try:
        body = json.loads(message)
    except ValueError as exc:
        raise LiveFormatError("live text message is not JSON") from exc
    if not isinstance(body, dict) or body.get("type") not in TEXT_TYPES:
        raise LiveFormatError("live text message has no known type")
    return body
