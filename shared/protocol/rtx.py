"""Retransmission (RFC 4588): the sender's bounded history and the RTX payload format.

An RTX packet travels in its own SSRC and payload type with its own sequence numbers; its
payload is the original sequence number (OSN, 2 bytes) followed by the original payload, and
it keeps the original timestamp and marker bit.
"""

from __future__ import annotations

import struct
from collections import OrderedDict

from shared.protocol.errors import MalformedPacket
from shared.protocol.rtp import RtpPacket


def wrap_rtx(original: RtpPacket, rtx_ssrc: int, rtx_pt: int, rtx_seq: int) -> RtpPacket:
    """The RTX packet carrying ``original``."""
    return RtpPacket(
        payload_type=rtx_pt,
        sequence=rtx_seq & 0xFFFF,
        timestamp=original.timestamp,
        ssrc=rtx_ssrc,
        payload=struct.pack("!H", original.sequence) + original.payload,
        marker=original.marker,
    )


def unwrap_rtx(packet: RtpPacket, media_ssrc: int, media_pt: int) -> RtpPacket:
    """The original packet inside an RTX packet.

    Raises
    ------
    MalformedPacket
        ``rtx-short`` when the payload has no OSN.
    """
    if len(packet.payload) < 2:
        raise MalformedPacket("rtx-short", "RTX payload without its original sequence number")
    (osn,) = struct.unpack_from("!H", packet.payload)
    return RtpPacket(media_pt, osn, packet.timestamp, media_ssrc, packet.payload[2:], packet.marker)


class SendHistory:
    """The last ``capacity`` media packets by sequence number, with their last send time.

    Parameters
    ----------
    capacity : int
        Packets kept (the oldest are forgotten first).
    """

    def __init__(self, capacity: int = 4096) -> None:
        self.capacity = capacity
        self._packets: OrderedDict[int, tuple[RtpPacket, float]] = OrderedDict()

    def __len__(self) -> int:
        return len(self._packets)

    def add(self, packet: RtpPacket, now: float) -> None:
        self._packets[packet.sequence] = (packet, now)
        self._packets.move_to_end(packet.sequence)
        while len(self._packets) > self.capacity:
            self._packets.popitem(last=False)

    def resend(self, sequence: int, now: float, min_interval: float) -> RtpPacket | None:
        """The packet to retransmit, or ``None`` when forgotten or resent under
        ``min_interval`` seconds ago (a duplicate NACK)."""
        entry = self._packets.get(sequence & 0xFFFF)
        if entry is None:
            return None
        packet, last = entry
        if now - last < min_interval:
            return None
        self._packets[packet.sequence] = (packet, now)
        return packet
