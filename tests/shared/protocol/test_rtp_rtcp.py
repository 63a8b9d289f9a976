"""RTP and RTCP round trips, checked against aiortc's independent parsers."""

from __future__ import annotations

import pytest
from aiortc import rtp as aio
from hypothesis import given
from hypothesis import strategies as st

from shared.protocol import rtcp, rtp
from shared.protocol.rtp import RtpPacket, parse_rtp, peek_header, seq_delta
from shared.protocol.stats import ReceptionStats, ntp_from_unix, round_trip_s, unix_from_ntp

packets = st.builds(
    RtpPacket,
    payload_type=st.integers(0, 127),
    sequence=st.integers(0, 65535),
    timestamp=st.integers(0, 2**32 - 1),
    ssrc=st.integers(0, 2**32 - 1),
    payload=st.binary(max_size=300),
    marker=st.booleans(),
    csrc=st.lists(st.integers(0, 2**32 - 1), max_size=15).map(tuple),
    extensions=st.dictionaries(st.integers(1, 14), st.binary(min_size=1, max_size=16), max_size=4),
)


@given(packets, st.integers(0, 255))
def test_rtp_round_trip_and_aiortc_agrees(packet: RtpPacket, padding: int) -> None:
    data = packet.serialize(padding)
    assert parse_rtp(data) == packet
    theirs = aio.RtpPacket.parse(data)
    assert (theirs.payload_type, theirs.sequence_number, theirs.timestamp, theirs.ssrc) == (
        packet.payload_type,
        packet.sequence,
        packet.timestamp,
        packet.ssrc,
    )
    assert theirs.marker == packet.marker and theirs.payload == packet.payload
    assert tuple(theirs.csrc) == packet.csrc
    assert peek_header(data) == (packet.ssrc, packet.extensions)


def test_extension_blocks_cached_per_session_but_each_packet_its_own() -> None:
    """A session's packets carry one extension block (the key id): built and parsed once,
    yet every parsed packet owns its extensions, and the caches stay bounded."""
    kid = bytes(range(10))
    a = RtpPacket(96, 1, 1000, 7, b"one", extensions={1: kid})
    b = RtpPacket(96, 2, 1000, 7, b"two", extensions={1: kid})
    pa, pb = parse_rtp(a.serialize()), parse_rtp(b.serialize())
    assert pa.extensions == pb.extensions == {1: kid}
    pa.extensions[1] = b"x" * 10  # as the SRTP layer sets a packet's key id in place
    assert pb.extensions == {1: kid} and parse_rtp(a.serialize()).extensions == {1: kid}
    assert peek_header(bytearray(b.serialize())) == (7, {1: kid})  # type: ignore[arg-type]
    for i in range(3 * rtp._EXT_CACHE_SIZE):  # distinct blocks: the caches do not grow
        parse_rtp(RtpPacket(96, i, 0, 7, b"", extensions={2: i.to_bytes(4, "big")}).serialize())
    assert len(rtp._parsed) <= rtp._EXT_CACHE_SIZE
    assert len(rtp._serialized) <= rtp._EXT_CACHE_SIZE
    with pytest.raises(ValueError, match="one-byte"):  # still checked, never cached
        RtpPacket(96, 1, 0, 7, b"", extensions={15: b"x"}).serialize()


def test_seq_delta_wraps() -> None:
    assert seq_delta(2, 65534) == 4
    assert seq_delta(65534, 2) == -4
    assert seq_delta(100, 100) == 0


@given(st.lists(st.integers(0, 65535), min_size=1, max_size=60, unique=True))
def test_nack_bitmask_round_trip(lost: list[int]) -> None:
    data = rtcp.Nack(11, 22, lost).serialize()
    (ours,) = rtcp.parse_compound(data)
    assert isinstance(ours, rtcp.Nack) and sorted(ours.lost) == sorted(lost)
    (theirs,) = aio.RtcpPacket.parse(data)
    assert sorted(theirs.lost) == sorted(lost) and theirs.media_ssrc == 22


def test_compound_report_feedback_and_aiortc() -> None:
    block = rtcp.ReportBlock(9, 25, -2, 131_000, 77, 0x12345678, 0x00010000)
    packets: list[rtcp.RtcpPacket] = [
        rtcp.SenderReport(1, ntp_from_unix(1.8e9), 3000, 10, 12000, [block]),
        rtcp.SourceDescription({1: "robot-7@ward-3"}),
        rtcp.ReceiverReport(2, [block]),
        rtcp.PictureLossIndication(2, 1),
        rtcp.FullIntraRequest(2, 1, 5),
        rtcp.Bye([1, 3]),
    ]
    data = rtcp.serialize_compound(packets)
    assert rtcp.parse_compound(data) == packets
    theirs = aio.RtcpPacket.parse(data)
    kinds = [type(p).__name__ for p in theirs]
    assert kinds[:4] == ["RtcpSrPacket", "RtcpSdesPacket", "RtcpRrPacket", "RtcpPsfbPacket"]
    sr = theirs[0]
    assert sr.sender_info.rtp_timestamp == 3000 and sr.reports[0].packets_lost == -2
    assert sr.reports[0].fraction_lost == 25 and sr.reports[0].jitter == 77
    assert theirs[1].chunks[0].items[0][1] == b"robot-7@ward-3"


def test_unknown_rtcp_types_are_skipped() -> None:
    app = b"\x80\xcc\x00\x02" + b"\x00" * 8  # APP, not used here
    data = app + rtcp.Bye([4]).serialize()
    assert rtcp.parse_compound(data) == [rtcp.Bye([4])]


def test_reception_statistics_and_rtt() -> None:
    stats = ReceptionStats(90_000)
    received = [s for s in range(65530, 65536 + 20) if s % 7 != 3]  # across the wrap
    for s in received:
        stats.update(s & 0xFFFF, 3000 * (s - 65530), 1.8e9 + (s - 65530) / 30)
    assert stats.expected == received[-1] - received[0] + 1
    assert stats.lost == stats.expected - len(received) == 3
    report = stats.report(5, 1.8e9 + 1)
    assert report.highest_sequence == received[-1] and report.cumulative_lost == 3
    assert report.fraction_lost == (stats.lost << 8) // stats.expected
    assert report.jitter < 5  # constant spacing: no jitter
    # RTT: the SR went out at t, the receiver held it 0.25 s, the report came back at t+0.3
    t = 1.8e9
    stats.last_sr_ntp, stats.last_sr_arrival = ntp_from_unix(t), t + 0.02
    block = stats.report(5, t + 0.27)
    rtt = round_trip_s(block, t + 0.3)
    assert rtt is not None and abs(rtt - 0.05) < 0.001
    assert abs(unix_from_ntp(ntp_from_unix(t)) - t) < 1e-6
