"""The audio session: Opus packets as RFC 7587 payloads, frame numbers from the timestamps,
repaired by the same FEC and NACK as the cameras, lip-synced through the sender reports."""

from __future__ import annotations

import os

import pytest

from shared.net.netem import LinkProfile, bursty
from shared.protocol.errors import MalformedPacket
from shared.protocol.payload import opus_fragment, opus_timestamp, opus_timestamp_base
from shared.protocol.rtcp import ReceiverReport, SenderReport, parse_compound
from shared.protocol.rtp import AUDIO_CLOCK_HZ, parse_rtp
from shared.protocol.session import (
    ReceivedFrame,
    ReceiverConfig,
    ReceiverSession,
    SenderConfig,
    SenderSession,
)
from shared.sim.stream import SyntheticStream

from .harness import KEY, simulate

#: Opus at 32 kbit/s in 20 ms frames: 80-byte packets, one RTP packet per frame.
VOICE = SyntheticStream(bitrate=32_000, fps=50, gop=1, key_ratio=1.0)


@pytest.mark.parametrize(
    "link",
    [LinkProfile(name="clean", delay=0.02), bursty(0.05, 4, delay=0.02)],
    ids=lambda p: p.name,
)
def test_audio_frames_arrive_whole_and_on_time(link: LinkProfile) -> None:
    tx, rx, frames = simulate(link, seconds=10, sender=SenderConfig.audio(),
                              receiver=ReceiverConfig.audio(), stream=VOICE)  # fmt: skip
    assert tx["frames_sent"] == 500
    assert rx["frames_complete"] >= 0.999 * 500 and rx["frames_corrupt"] == 0
    assert [f.number for f, fate in frames if fate != "lost"] == sorted(
        {f.number for f, fate in frames if fate != "lost"}
    )
    if link.loss:
        assert rx["packets_lost_before_repair"] > 0
        assert rx["packets_recovered_fec"] + rx["packets_recovered_rtx"] > 0


def test_payload_is_the_opus_packet_and_timestamps_count_samples() -> None:
    """What a standard RFC 7587 receiver sees: PT 111, the packet untouched, the timestamp
    advancing 960 per 20 ms frame from the session's base; the marker on the first only."""
    cfg = SenderConfig.audio(srtp=False, fec="off")
    tx = SenderSession(KEY, cfg, 1000.0)
    base = opus_timestamp_base(tx.ssrcs.media)
    packets = []
    for k in range(5, 9):
        out = tx.send_frame(bytes([0x78, k]) * 30, True, 1000.0 + k * 0.02, frame=k,
                            capture_time=1000.0 + k * 0.02)  # fmt: skip
        assert len(out) == 1
        packets.append(parse_rtp(out[0]))
    assert {p.payload_type for p in packets} == {111}
    assert [p.timestamp for p in packets] == [opus_timestamp(base, k, 960) for k in range(5, 9)]
    assert [p.marker for p in packets] == [True, False, False, False]
    assert packets[1].payload == bytes([0x78, 6]) * 30
    assert cfg.clock_hz == AUDIO_CLOCK_HZ == 48_000


def test_no_sender_report_before_the_first_frame_then_an_exact_one() -> None:
    """Before its first frame an Opus sender has no media clock: it sends an empty RR (the
    path for feedback), never an SR that would misdate the first frames."""
    tx = SenderSession(KEY, SenderConfig.audio(srtp=False), 1000.0)
    early = parse_compound(tx.report(1000.0))
    assert isinstance(early[0], ReceiverReport) and not early[0].reports
    tx.anchor(40, 1000.8)
    sr = parse_compound(tx.report(1000.9))[0]
    assert isinstance(sr, SenderReport)
    base = opus_timestamp_base(tx.ssrcs.media)
    assert sr.rtp_timestamp == opus_timestamp(base, 40, 960) + round(0.1 * 48_000)


def test_capture_times_and_indices_survive_through_the_receiver() -> None:
    now = 1_800_000_000.0
    salt = os.urandom(8)
    tx = SenderSession(KEY, SenderConfig.audio(), now, salt=salt)
    got: list[ReceivedFrame] = []
    rx = ReceiverSession(KEY, ReceiverConfig.audio(), now, salt=salt, first_index=300,
                         on_frame=got.append)  # fmt: skip
    tx.anchor(300, now)
    rx.on_rtcp(tx.report(now), ("robot", 2), now)
    for k in range(300, 400):
        t = now + (k - 300) * 0.02
        for d in tx.send_frame(b"\xf8" + bytes(70), True, t, frame=k, capture_time=t):
            rx.on_rtp(d, ("robot", 1), t + 0.01)
        rx.poll(t + 0.011)
    rx.poll(now + 5)
    assert [f.index for f in got] == list(range(300, 400))
    assert all(f.capture_time == pytest.approx(now + (f.index - 300) * 0.02, abs=1e-4)
               for f in got)  # fmt: skip


@pytest.mark.parametrize(
    ("payload", "ts", "reason"),
    [(b"", 0, "opus-empty"), (bytes(1276), 0, "opus-size"), (b"\x78", 961, "opus-timestamp")],
)
def test_malformed_opus_payloads_are_refused(payload: bytes, ts: int, reason: str) -> None:
    with pytest.raises(MalformedPacket) as err:
        opus_fragment(payload, ts, 0, 960)
    assert err.value.reason == reason


def test_an_opus_sender_refuses_a_packet_too_large() -> None:
    tx = SenderSession(KEY, SenderConfig.audio(), 1000.0)
    with pytest.raises(ValueError, match="does not fit"):
        tx.send_frame(bytes(1300), True, 1000.0)
