"""The duplex's wire format: the physician's camera and microphone, unit by unit, to the robot.

The physician's client codes the browser's camera (H.264, Annex B, libx264) and microphone
(Opus, 20 ms packets) and sends each unit in one binary WebSocket message to the file server
(``wss://.../visits/{visit_id}/duplex``), which forwards the message unchanged to the visit's
robot (``wss://.../ingest/visits/{visit_id}/duplex``, a WebSocket the robot opens when its
control channel says ``request`` ``duplex``). A message is one byte naming the stream, then
the live relay's header and the unit (:mod:`shared.protocol.live`, big-endian)::

    stream u8 ("V" video, "A" audio) | magic "TL" | version u8 | flags u8 | index u64
    | captured_at f64 | relayed_at f64 | rtp_timestamp u32 | unit bytes ...

``captured_at`` is the physician machine's clock (Unix seconds) when the picture reached
the client, or the first sample of the audio packet; ``relayed_at`` is 0 (the server does
not rewrite the message); ``rtp_timestamp`` is not set. *Text* messages are the live
relay's: ``hello`` (server: the call is open, both ends are there), ``end`` (server:
``reason``, then the close), ``key_frame`` (robot: its decoder lost sync, the physician's
encoder should send a key picture; forwarded by the server). Close codes are the live
relay's (1008: refused or cut off, with the reason).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from shared.protocol import live

VIDEO, AUDIO = b"V", b"A"
Kind = Literal["video", "audio"]
_KIND = {VIDEO[0]: "video", AUDIO[0]: "audio"}
_TAG = {"video": VIDEO, "audio": AUDIO}
#: Largest duplex message accepted (bytes): a 640x360 key picture is far below it.
MAX_MESSAGE = 4 << 20


@dataclass(frozen=True, slots=True)
class DuplexUnit:
    """One unit of the physician's media.

    Attributes
    ----------
    kind : {"video", "audio"}
    index : int
        The unit's number in its stream (from 0 for each call).
    key : bool
        A key picture (video; every Opus packet is one).
    captured_at : float
        Unix seconds, the physician machine's clock.
    data : bytes
        An H.264 access unit (Annex B) or an Opus packet.
    """

    kind: Kind
    index: int
    key: bool
    captured_at: float
    data: bytes


def pack(unit: DuplexUnit) -> bytes:
    """One binary message."""
    head = live.pack_header(unit.index, unit.key, unit.captured_at, 0.0, None)
    return _TAG[unit.kind] + head + unit.data


def parse(message: bytes) -> DuplexUnit:
    """Parse one binary message.

    Raises
    ------
    shared.protocol.live.LiveFormatError
        An unknown stream byte, or not a live unit after it.
    """
    if len(message) > MAX_MESSAGE:
        raise live.LiveFormatError(f"duplex message of {len(message)} bytes")
    kind = _KIND.get(message[0]) if message else None
    if kind is None:
        raise live.LiveFormatError("not a duplex message (unknown stream)")
    unit = live.parse_unit(message[1:])
    return DuplexUnit(kind, unit.index, unit.key, unit.captured_at, unit.data)  # type: ignore[arg-type]
