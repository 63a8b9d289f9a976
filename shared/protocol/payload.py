"""RTP payload formats: our access units, and H.264 (RFC 6184) for the libx264 layer.

**Access-unit format** (``TMAU``, version 1). An access unit (one coded frame of our codecs,
independently framed) is cut into fragments that fit the path MTU; every fragment is one RTP
packet of the frame's timestamp, the marker bit on the last one. Each payload starts with::

    0        1        2        3        4        5
    +--------+--------+--------+--------+--------+--------+
    |V=1|K|rs|  frame number   | index (12) | count (12)   |
    +--------+--------+--------+--------+--------+--------+

``K`` marks a decoder refresh point (a key frame), the frame number counts access units in
decode order (16 bits, wrapping) so a receiver sees a whole frame go missing, and
``index``/``count`` place the fragment, so any one fragment tells which sequence numbers its
frame spans: ``sequence - index .. sequence - index + count - 1``.

**H.264** (RFC 6184, packetization-mode 1): NAL units that fit travel as single NAL unit
packets, larger ones as FU-A fragments; the depacketizer also accepts STAP-A.

**Opus** (RFC 7587): one Opus packet (one 20 ms frame of the robot's microphone) is the whole
RTP payload, nothing added, so any RFC 7587 receiver plays the session. The frame number the
receiver needs (the manifest's index, surviving reconnects) comes from the RTP timestamp,
which counts the 48 kHz samples: frame ``k`` has timestamp ``base + k * samples`` (mod
2**32), ``base`` derived from the session's keys like its SSRCs (:func:`opus_timestamp_base`),
so both ends know it and it still looks random on the wire (RFC 3550's advice).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

from shared.protocol.errors import MalformedPacket

AU_HEADER = struct.Struct("!BHBH")
#: Most fragments an access unit may have (12 bits).
MAX_FRAGMENTS = 4095


@dataclass(slots=True, frozen=True)
class Fragment:
    """The parsed header of one access-unit fragment plus its data."""

    key: bool
    frame: int
    index: int
    count: int
    data: bytes


def fragment_au(au: bytes, frame: int, key: bool, max_payload: int) -> list[bytes]:
    """Cut an access unit into RTP payloads of at most ``max_payload`` bytes each."""
    room = max_payload - AU_HEADER.size
    if room < 1:
        raise ValueError(f"max_payload {max_payload} leaves no room for data")
    count = max(1, -(-len(au) // room))
    if count > MAX_FRAGMENTS:
        raise ValueError(f"access unit of {len(au)} bytes needs {count} fragments (max 4095)")
    first = 0x40 | (0x20 if key else 0)
    out = []
    for i in range(count):
        packed = (i << 12) | count
        head = AU_HEADER.pack(first, frame & 0xFFFF, packed >> 16, packed & 0xFFFF)
        out.append(head + au[i * room : (i + 1) * room])
    return out


def parse_fragment(payload: bytes) -> Fragment:
    """Parse one access-unit fragment.

    Raises
    ------
    MalformedPacket
        ``au-short``, ``au-version``, ``au-fragment``.
    """
    if len(payload) < AU_HEADER.size:
        raise MalformedPacket("au-short", f"access-unit payload of {len(payload)} bytes")
    first, frame, hi, lo = AU_HEADER.unpack_from(payload)
    if first >> 6 != 1:
        raise MalformedPacket("au-version", f"access-unit format version {first >> 6}")
    packed = hi << 16 | lo
    index, count = packed >> 12, packed & 0xFFF
    if count == 0 or index >= count:
        raise MalformedPacket("au-fragment", f"fragment {index} of {count}")
    return Fragment(bool(first & 0x20), frame, index, count, payload[AU_HEADER.size :])


# --- Opus, RFC 7587 -------------------------------------------------------------------------

#: Largest Opus packet (RFC 6716, section 3.4: 1275 bytes per frame, one frame per packet).
MAX_OPUS_PACKET = 1275


def opus_timestamp_base(media_ssrc: int) -> int:
    """The RTP timestamp of audio frame 0 of a session: its media SSRC (derived from the
    device key and the session salt, so the receiver knows it, random-looking to others)."""
    return media_ssrc & 0xFFFFFFFF


def opus_timestamp(base: int, frame: int, samples: int) -> int:
    """The RTP timestamp of audio frame ``frame`` (``samples`` per frame at the media clock)."""
    return (base + frame * samples) & 0xFFFFFFFF


def opus_fragment(payload: bytes, timestamp: int, base: int, samples: int) -> Fragment:
    """The one-fragment frame an Opus packet is, its 16-bit frame number from the timestamp.

    Raises
    ------
    MalformedPacket
        ``opus-empty`` (no TOC byte), ``opus-size`` (over 1275 bytes), ``opus-timestamp``
        (not on a frame boundary of this session).
    """
    if not payload:
        raise MalformedPacket("opus-empty", "an Opus payload needs at least its TOC byte")
    if len(payload) > MAX_OPUS_PACKET:
        raise MalformedPacket("opus-size", f"Opus packet of {len(payload)} bytes (max 1275)")
    offset = (timestamp - base) & 0xFFFFFFFF
    if offset % samples:
        raise MalformedPacket("opus-timestamp", f"timestamp {timestamp} is not a frame start")
    return Fragment(True, (offset // samples) & 0xFFFF, 0, 1, payload)


# --- H.264, RFC 6184 ---------------------------------------------------------------------

_FU_A, _STAP_A = 28, 24


def split_annexb(stream: bytes) -> list[bytes]:
    """NAL units of an Annex B byte stream (start codes removed)."""
    nals: list[bytes] = []
    i, n = 0, len(stream)
    starts: list[tuple[int, int]] = []
    while True:
        j = stream.find(b"\x00\x00\x01", i)
        if j < 0:
            break
        begin = j - 1 if j > 0 and stream[j - 1] == 0 else j
        starts.append((begin, j + 3))
        i = j + 3
    for idx, (_, data_start) in enumerate(starts):
        end = starts[idx + 1][0] if idx + 1 < len(starts) else n
        nal = stream[data_start:end]
        if nal:
            nals.append(nal)
    return nals


def packetize_h264(nals: list[bytes], max_payload: int) -> list[bytes]:
    """RFC 6184 payloads (single NAL unit packets and FU-A) for one access unit."""
    out: list[bytes] = []
    for nal in nals:
        if len(nal) <= max_payload:
            out.append(nal)
            continue
        header = nal[0]
        indicator = (header & 0xE0) | _FU_A
        body = nal[1:]
        room = max_payload - 2
        chunks = [body[i : i + room] for i in range(0, len(body), room)]
        for i, chunk in enumerate(chunks):
            fu = (header & 0x1F) | (0x80 if i == 0 else 0) | (0x40 if i == len(chunks) - 1 else 0)
            out.append(bytes([indicator, fu]) + chunk)
    return out


class H264Depacketizer:
    """Rebuilds Annex B access units from RFC 6184 payloads of one frame.

    Feed payloads in sequence order with :meth:`push`; :meth:`access_unit` returns the frame's
    Annex B bytes. A broken FU-A (a missing start or middle) raises :class:`MalformedPacket`.
    """

    def __init__(self) -> None:
        self._nals: list[bytes] = []
        self._fu: bytearray | None = None

    def push(self, payload: bytes) -> None:
        if not payload:
            raise MalformedPacket("h264-empty", "empty H.264 payload")
        kind = payload[0] & 0x1F
        if kind == _FU_A:
            if len(payload) < 2:
                raise MalformedPacket("h264-fu", "FU-A without its FU header")
            fu = payload[1]
            if fu & 0x80:
                self._fu = bytearray([(payload[0] & 0xE0) | (fu & 0x1F)]) + payload[2:]
            elif self._fu is None:
                raise MalformedPacket("h264-fu", "FU-A continuation without a start")
            else:
                self._fu += payload[2:]
            if fu & 0x40 and self._fu is not None:
                self._nals.append(bytes(self._fu))
                self._fu = None
        elif kind == _STAP_A:
            pos = 1
            while pos < len(payload):
                if pos + 2 > len(payload):
                    raise MalformedPacket("h264-stap", "STAP-A size field past the end")
                (size,) = struct.unpack_from("!H", payload, pos)
                if size == 0 or pos + 2 + size > len(payload):
                    raise MalformedPacket("h264-stap", f"STAP-A unit of {size} bytes")
                self._nals.append(payload[pos + 2 : pos + 2 + size])
                pos += 2 + size
        elif 1 <= kind <= 23:
            self._nals.append(payload)
        else:
            raise MalformedPacket("h264-type", f"NAL unit type {kind} not in packetization-mode 1")

    def access_unit(self) -> bytes:
        """The frame so far as Annex B; resets for the next frame."""
        if self._fu is not None:
            self._fu = None
            self._nals = []
            raise MalformedPacket("h264-fu", "frame ends inside an FU-A")
        out = b"".join(b"\x00\x00\x00\x01" + n for n in self._nals)
        self._nals = []
        return out
