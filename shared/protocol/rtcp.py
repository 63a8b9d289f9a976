"""RTCP packets: SR, RR, SDES CNAME, BYE (RFC 3550), generic NACK (RFC 4585), PLI and FIR
(RFC 4585, RFC 5104); compound packets in and out.

Unknown packet types inside a compound are skipped (RFC 3550 asks receivers to ignore what
they do not know); lengths, counts and padding are checked before anything is read.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from shared.protocol.errors import MalformedPacket

SR, RR, SDES, BYE, RTPFB, PSFB = 200, 201, 202, 203, 205, 206
_FMT_NACK, _FMT_PLI, _FMT_FIR = 1, 1, 4
_SDES_CNAME = 1

_COMMON = struct.Struct("!BBH")
_BLOCK = struct.Struct("!IIIIII")


@dataclass(slots=True)
class ReportBlock:
    """One reception report (RFC 3550 section 6.4.1).

    Attributes
    ----------
    ssrc : int
        The source reported on.
    fraction_lost : int
        Loss since the last report, in 1/256.
    cumulative_lost : int
        Packets lost since the start (24-bit signed).
    highest_sequence : int
        Extended highest sequence number received.
    jitter : int
        Interarrival jitter, in media clock units.
    lsr : int
        Middle 32 bits of the last SR's NTP timestamp (0 if none).
    dlsr : int
        Delay since that SR, in 1/65536 s.
    """

    ssrc: int
    fraction_lost: int
    cumulative_lost: int
    highest_sequence: int
    jitter: int
    lsr: int = 0
    dlsr: int = 0

    def serialize(self) -> bytes:
        lost = max(-0x800000, min(0x7FFFFF, self.cumulative_lost)) & 0xFFFFFF
        return _BLOCK.pack(
            self.ssrc,
            (self.fraction_lost & 0xFF) << 24 | lost,
            self.highest_sequence & 0xFFFFFFFF,
            self.jitter & 0xFFFFFFFF,
            self.lsr,
            self.dlsr,
        )

    @classmethod
    def parse(cls, data: bytes, pos: int) -> ReportBlock:
        ssrc, loss, high, jitter, lsr, dlsr = _BLOCK.unpack_from(data, pos)
        lost = loss & 0xFFFFFF
        if lost & 0x800000:
            lost -= 0x1000000
        return cls(ssrc, loss >> 24, lost, high, jitter, lsr, dlsr)


@dataclass(slots=True)
class SenderReport:
    """RTCP SR: the sender's NTP/RTP timestamp pair and counts, plus reception reports.

    Attributes
    ----------
    ssrc : int
    ntp : int
        64-bit NTP timestamp (seconds since 1900 in 32.32 fixed point).
    rtp_timestamp : int
        The media timestamp of the same instant.
    packets, octets : int
        Sent so far (octets of payload).
    reports : list of ReportBlock
    """

    ssrc: int
    ntp: int
    rtp_timestamp: int
    packets: int
    octets: int
    reports: list[ReportBlock] = field(default_factory=list)

    def serialize(self) -> bytes:
        body = struct.pack(
            "!IQIII", self.ssrc, self.ntp, self.rtp_timestamp, self.packets, self.octets
        )
        return _wrap(SR, len(self.reports), body + b"".join(r.serialize() for r in self.reports))


@dataclass(slots=True)
class ReceiverReport:
    """RTCP RR: reception reports from a participant that does not send media."""

    ssrc: int
    reports: list[ReportBlock] = field(default_factory=list)

    def serialize(self) -> bytes:
        body = struct.pack("!I", self.ssrc) + b"".join(r.serialize() for r in self.reports)
        return _wrap(RR, len(self.reports), body)


@dataclass(slots=True)
class SourceDescription:
    """RTCP SDES with one CNAME per source (other items are skipped when parsing)."""

    cnames: dict[int, str]

    def serialize(self) -> bytes:
        chunks = b""
        for ssrc, cname in self.cnames.items():
            text = cname.encode()[:255]
            chunk = struct.pack("!IBB", ssrc, _SDES_CNAME, len(text)) + text + b"\x00"
            chunks += chunk + bytes(-len(chunk) % 4)
        return _wrap(SDES, len(self.cnames), chunks)


@dataclass(slots=True)
class Bye:
    """RTCP BYE: these sources leave."""

    ssrcs: list[int]

    def serialize(self) -> bytes:
        return _wrap(BYE, len(self.ssrcs), b"".join(struct.pack("!I", s) for s in self.ssrcs))


@dataclass(slots=True)
class Nack:
    """Generic NACK (RFC 4585 section 6.2.1): lost sequence numbers of ``media_ssrc``."""

    sender_ssrc: int
    media_ssrc: int
    lost: list[int]

    def serialize(self) -> bytes:
        fci = b""
        items = sorted({s & 0xFFFF for s in self.lost})
        while items:
            pid = items.pop(0)
            blp = 0
            for s in list(items):
                d = (s - pid) & 0xFFFF
                if 1 <= d <= 16:
                    blp |= 1 << (d - 1)
                    items.remove(s)
            fci += struct.pack("!HH", pid, blp)
        return _wrap(RTPFB, _FMT_NACK, struct.pack("!II", self.sender_ssrc, self.media_ssrc) + fci)


@dataclass(slots=True)
class PictureLossIndication:
    """PLI (RFC 4585 section 6.3.1): the receiver lost a picture; send a key frame."""

    sender_ssrc: int
    media_ssrc: int

    def serialize(self) -> bytes:
        return _wrap(PSFB, _FMT_PLI, struct.pack("!II", self.sender_ssrc, self.media_ssrc))


@dataclass(slots=True)
class FullIntraRequest:
    """FIR (RFC 5104 section 4.3.1): a decoder refresh point, numbered by ``command_seq``."""

    sender_ssrc: int
    media_ssrc: int
    command_seq: int

    def serialize(self) -> bytes:
        body = struct.pack("!IIIB3x", self.sender_ssrc, 0, self.media_ssrc, self.command_seq & 0xFF)
        return _wrap(PSFB, _FMT_FIR, body)


RtcpPacket = (
    SenderReport
    | ReceiverReport
    | SourceDescription
    | Bye
    | Nack
    | PictureLossIndication
    | FullIntraRequest
)


def _wrap(packet_type: int, count: int, body: bytes) -> bytes:
    assert len(body) % 4 == 0 and count < 32
    return _COMMON.pack(0x80 | count, packet_type, len(body) // 4) + body


def serialize_compound(packets: list[RtcpPacket]) -> bytes:
    """Concatenate RTCP packets into one compound datagram."""
    return b"".join(p.serialize() for p in packets)


def _need(body: bytes, size: int, what: str) -> None:
    if len(body) < size:
        raise MalformedPacket("rtcp-length", f"RTCP {what} needs {size} bytes, has {len(body)}")


def _parse_one(packet_type: int, count: int, body: bytes) -> RtcpPacket | None:
    if packet_type == SR:
        _need(body, 24 + 24 * count, "SR")
        ssrc, ntp, rtp_ts, packets, octets = struct.unpack_from("!IQIII", body)
        blocks = [ReportBlock.parse(body, 24 + 24 * i) for i in range(count)]
        return SenderReport(ssrc, ntp, rtp_ts, packets, octets, blocks)
    if packet_type == RR:
        _need(body, 4 + 24 * count, "RR")
        (ssrc,) = struct.unpack_from("!I", body)
        return ReceiverReport(ssrc, [ReportBlock.parse(body, 4 + 24 * i) for i in range(count)])
    if packet_type == SDES:
        return SourceDescription(_parse_sdes(count, body))
    if packet_type == BYE:
        _need(body, 4 * count, "BYE")
        return Bye(list(struct.unpack_from(f"!{count}I", body)))
    if packet_type == RTPFB and count == _FMT_NACK:
        _need(body, 8, "NACK")
        sender, media = struct.unpack_from("!II", body)
        lost: list[int] = []
        for pos in range(8, len(body) - 3, 4):
            pid, blp = struct.unpack_from("!HH", body, pos)
            lost.append(pid)
            lost.extend((pid + i + 1) & 0xFFFF for i in range(16) if blp >> i & 1)
        return Nack(sender, media, lost)
    if packet_type == PSFB and count == _FMT_PLI:
        _need(body, 8, "PLI")
        return PictureLossIndication(*struct.unpack_from("!II", body))
    if packet_type == PSFB and count == _FMT_FIR:
        _need(body, 16, "FIR")
        sender, _, media, cmd = struct.unpack_from("!IIIB", body)
        return FullIntraRequest(sender, media, cmd)
    return None  # a type or feedback format we do not use: ignored


def _parse_sdes(count: int, body: bytes) -> dict[int, str]:
    cnames: dict[int, str] = {}
    pos = 0
    for _ in range(count):
        _need(body, pos + 4, "SDES chunk")
        (ssrc,) = struct.unpack_from("!I", body, pos)
        pos += 4
        while True:
            _need(body, pos + 1, "SDES item")
            kind = body[pos]
            if kind == 0:  # end of items: skip to the next 32-bit boundary
                pos += 4 - pos % 4
                break
            _need(body, pos + 2, "SDES item")
            size = body[pos + 1]
            _need(body, pos + 2 + size, "SDES item")
            if kind == _SDES_CNAME:
                cnames[ssrc] = body[pos + 2 : pos + 2 + size].decode("utf-8", "replace")
            pos += 2 + size
    return cnames


def parse_compound(data: bytes) -> list[RtcpPacket]:
    """Parse a compound RTCP datagram.

    Raises
    ------
    MalformedPacket
        ``rtcp-short``, ``rtcp-version``, ``rtcp-length``, ``rtcp-padding``.
    """
    if len(data) < 4:
        raise MalformedPacket("rtcp-short", f"RTCP datagram of {len(data)} bytes")
    out: list[RtcpPacket] = []
    pos = 0
    while pos < len(data):
        if pos + 4 > len(data):
            raise MalformedPacket("rtcp-length", "trailing bytes after the last RTCP packet")
        first, packet_type, words = _COMMON.unpack_from(data, pos)
        if first >> 6 != 2:
            raise MalformedPacket("rtcp-version", f"RTCP version {first >> 6}, expected 2")
        end = pos + 4 + 4 * words
        if end > len(data):
            raise MalformedPacket("rtcp-length", f"RTCP length {words} words runs past the end")
        body = data[pos + 4 : end]
        if first & 0x20:
            pad = body[-1] if body else 0
            if end != len(data) or pad == 0 or pad > len(body):
                raise MalformedPacket("rtcp-padding", f"RTCP padding count {pad} does not fit")
            body = body[:-pad]
        packet = _parse_one(packet_type, first & 0x1F, body)
        if packet is not None:
            out.append(packet)
        pos = end
    return out
