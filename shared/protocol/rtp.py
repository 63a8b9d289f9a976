"""RTP packets (RFC 3550 section 5.1) and one-byte header extensions (RFC 8285).

The parser checks every length against the datagram before it reads: a truncated header,
a CSRC count or extension length past the end, or padding that claims more bytes than the
packet has raise :class:`~shared.protocol.errors.MalformedPacket` with a reason slug.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

from shared.protocol.errors import MalformedPacket

#: RTP header length without CSRCs or extension, bytes.
HEADER_SIZE = 12
#: RFC 8285 one-byte header extension profile.
ONE_BYTE_PROFILE = 0xBEDE
#: The 90 kHz media clock of video (RFC 3551).
VIDEO_CLOCK_HZ = 90_000
#: Opus (RFC 7587): the RTP clock is 48 kHz whatever the coded bandwidth.
AUDIO_CLOCK_HZ = 48_000

_HEADER = struct.Struct("!BBHII")


def seq_delta(a: int, b: int) -> int:
    """Signed distance ``a - b`` between two 16-bit sequence numbers, in [-32768, 32767]."""
    return ((a - b + 0x8000) & 0xFFFF) - 0x8000


@dataclass(slots=True)
class RtpPacket:
    """One RTP packet.

    Attributes
    ----------
    payload_type : int
        7 bits.
    sequence : int
        16-bit sequence number.
    timestamp : int
        32-bit media timestamp (90 kHz for video).
    ssrc : int
        32-bit synchronisation source.
    payload : bytes
        The payload, padding removed.
    marker : bool
        The marker bit (last packet of a frame for video).
    csrc : tuple of int
        Contributing sources.
    extensions : dict of int to bytes
        RFC 8285 one-byte header extension elements, id (1-14) to data (1-16 bytes).
    """

    payload_type: int
    sequence: int
    timestamp: int
    ssrc: int
    payload: bytes = b""
    marker: bool = False
    csrc: tuple[int, ...] = ()
    extensions: dict[int, bytes] = field(default_factory=dict)

    def serialize(self, padding: int = 0) -> bytes:
        """The packet's bytes, optionally padded by ``padding`` bytes (1-255)."""
        if not 0 <= padding <= 255:
            raise ValueError("padding must be 0-255 bytes")
        ext = _serialize_extensions(self.extensions) if self.extensions else b""
        first = 0x80 | (0x20 if padding else 0) | (0x10 if ext else 0) | len(self.csrc)
        second = (0x80 if self.marker else 0) | (self.payload_type & 0x7F)
        parts = [_HEADER.pack(first, second, self.sequence & 0xFFFF, self.timestamp, self.ssrc)]
        parts.extend(struct.pack("!I", c) for c in self.csrc)
        parts.append(ext)
        parts.append(self.payload)
        if padding:
            parts.append(bytes(padding - 1) + bytes([padding]))
        return b"".join(parts)


#: Serialized extension blocks and parsed ones, by their elements and bytes: a session's
#: packets all carry the same block (its key id) until it rekeys, so each is built or
#: parsed once, not per packet. Bounded (cleared when full: a flood of distinct blocks
#: costs what it cost without the cache).
_EXT_CACHE_SIZE = 256
_serialized: dict[tuple[tuple[int, bytes], ...], bytes] = {}
_parsed: dict[bytes, dict[int, bytes]] = {}


def _serialize_extensions(elements: dict[int, bytes]) -> bytes:
    key = tuple(elements.items())
    try:
        block = _serialized.get(key)
    except TypeError:  # unhashable element data (a bytearray): built each time
        return _build_extensions(elements)
    if block is None:
        block = _build_extensions(elements)
        if len(_serialized) >= _EXT_CACHE_SIZE:
            _serialized.clear()
        _serialized[key] = block
    return block


def _build_extensions(elements: dict[int, bytes]) -> bytes:
    body = bytearray()
    for ident, data in sorted(elements.items()):
        if not 1 <= ident <= 14 or not 1 <= len(data) <= 16:
            raise ValueError("one-byte extension elements need id 1-14 and 1-16 bytes")
        body.append((ident << 4) | (len(data) - 1))
        body += data
    body += bytes(-len(body) % 4)
    return struct.pack("!HH", ONE_BYTE_PROFILE, len(body) // 4) + bytes(body)


def _parse_extensions(profile: int, body: bytes) -> dict[int, bytes]:
    if profile != ONE_BYTE_PROFILE:
        return {}  # a profile we do not speak: skipped, as RFC 3550 allows
    if type(body) is not bytes:
        body = bytes(body)
    known = _parsed.get(body)
    if known is None:
        known = _read_extensions(body)  # raises for a malformed block: never cached
        if len(_parsed) >= _EXT_CACHE_SIZE:
            _parsed.clear()
        _parsed[body] = known
    return dict(known)  # the caller's own (packets' extensions are changed in place)


def _read_extensions(body: bytes) -> dict[int, bytes]:
    out: dict[int, bytes] = {}
    i = 0
    while i < len(body):
        ident, size = body[i] >> 4, (body[i] & 0x0F) + 1
        if ident == 0:  # padding byte
            i += 1
            continue
        if ident == 15:  # reserved: stop processing (RFC 8285 section 4.2)
            break
        if i + 1 + size > len(body):
            raise MalformedPacket("rtp-extension", "header extension element runs past its block")
        out[ident] = bytes(body[i + 1 : i + 1 + size])
        i += 1 + size
    return out


def _parse_header(
    data: bytes,
) -> tuple[int, int, int, int, int, tuple[int, ...], dict[int, bytes], int]:
    if len(data) < HEADER_SIZE:
        raise MalformedPacket("rtp-short", f"RTP packet of {len(data)} bytes: header needs 12")
    first, second, seq, ts, ssrc = _HEADER.unpack_from(data)
    if first >> 6 != 2:
        raise MalformedPacket("rtp-version", f"RTP version {first >> 6}, expected 2")
    cc = first & 0x0F
    pos = HEADER_SIZE + 4 * cc
    if pos > len(data):
        raise MalformedPacket("rtp-csrc", f"CSRC count {cc} runs past the {len(data)}-byte packet")
    csrc = struct.unpack_from(f"!{cc}I", data, HEADER_SIZE) if cc else ()
    extensions: dict[int, bytes] = {}
    if first & 0x10:
        if pos + 4 > len(data):
            raise MalformedPacket("rtp-extension", "header extension header past the packet end")
        profile, words = struct.unpack_from("!HH", data, pos)
        end = pos + 4 + 4 * words
        if end > len(data):
            raise MalformedPacket("rtp-extension", f"header extension of {words} words too long")
        extensions = _parse_extensions(profile, data[pos + 4 : end])
        pos = end
    return first, second, seq, ts, ssrc, tuple(csrc), extensions, pos


def peek_header(data: bytes) -> tuple[int, dict[int, bytes]]:
    """SSRC and header extensions of an RTP packet whose payload may be encrypted (SRTP
    leaves the header in the clear); raises :class:`MalformedPacket` like :func:`parse_rtp`."""
    header = _parse_header(data)
    return header[4], header[6]


def parse_rtp(data: bytes) -> RtpPacket:
    """Parse one RTP packet.

    Parameters
    ----------
    data : bytes
        One datagram.

    Returns
    -------
    RtpPacket

    Raises
    ------
    MalformedPacket
        ``rtp-short``, ``rtp-version``, ``rtp-csrc``, ``rtp-extension``, ``rtp-padding``.
    """
    first, second, seq, ts, ssrc, csrc, extensions, pos = _parse_header(data)
    stop = len(data)
    if first & 0x20:
        pad = data[-1]
        if pad == 0 or pos + pad > len(data):
            raise MalformedPacket("rtp-padding", f"padding count {pad} does not fit the packet")
        stop -= pad
    return RtpPacket(
        payload_type=second & 0x7F,
        sequence=seq,
        timestamp=ts,
        ssrc=ssrc,
        payload=bytes(data[pos:stop]),
        marker=bool(second & 0x80),
        csrc=csrc,
        extensions=extensions,
    )
