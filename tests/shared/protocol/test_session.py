"""Sessions end to end in virtual time over emulated links: loss repaired by FEC and NACK,
hostile packets dropped and counted, the stream carrying on through roaming and rekeys."""

from __future__ import annotations

import logging
import os
import random
from typing import Any

import pytest

from shared.net.netem import LinkProfile, bursty
from shared.protocol.rtp import RtpPacket
from shared.protocol.session import (
    ReceivedFrame,
    ReceiverConfig,
    ReceiverSession,
    Reservoir,
    SenderConfig,
    SenderSession,
)
from shared.protocol.srtp import KEY_ID_EXTENSION, SENDER, SrtpEndpoint
from shared.protocol.stats import ntp_from_unix
from shared.protocol.sync import MediaClock, playout_offsets
from shared.sim.stream import SyntheticStream

from .harness import KEY, simulate

DELAY = 0.02


def test_clean_link_delivers_every_frame_intact() -> None:
    tx, rx, frames = simulate(LinkProfile(delay=DELAY), seconds=4)
    assert rx["frames_complete"] == tx["frames_sent"] == 120
    assert rx["frames_corrupt"] == 0 and rx["packets_lost_after_repair"] == 0
    assert tx["rtx_packets"] == 0 and rx["dropped"] == {}
    assert 19.0 < rx["latency_ms_p50"] < 25.0  # the 20 ms link, through the SR clock mapping


@pytest.mark.parametrize(
    "link",
    [LinkProfile(name="random-5", delay=DELAY, loss=0.05), bursty(0.05, 4, delay=DELAY)],
    ids=lambda p: p.name,
)
def test_five_percent_loss_fec_and_nack_deliver_on_time(link: LinkProfile) -> None:
    tx, rx, _ = simulate(link, seconds=20, seed=11)
    assert rx["packets_lost_before_repair"] > 0.03 * rx["packets_expected"]
    assert rx["packets_recovered_fec"] > 0 and rx["packets_recovered_rtx"] > 0
    assert rx["frames_complete"] >= 0.999 * tx["frames_sent"]
    assert rx["frames_corrupt"] == 0
    assert tx["overhead"] <= 0.25


def test_fec_alone_and_nack_alone_each_repair() -> None:
    link = LinkProfile(delay=DELAY, loss=0.03)
    tx, rx, _ = simulate(link, seconds=6, sender=SenderConfig(nack=False))
    assert tx["rtx_packets"] == 0 and rx["packets_recovered_fec"] > 0
    assert rx["packets_lost_after_repair"] < rx["packets_lost_before_repair"]
    tx, rx, _ = simulate(link, seconds=6, sender=SenderConfig(fec="off"))
    assert tx["fec_packets"] == 0 and rx["packets_recovered_rtx"] > 0
    assert rx["frames_complete"] >= 0.99 * tx["frames_sent"]


def test_fec_follows_the_reported_loss() -> None:
    tx_low, _, _ = simulate(LinkProfile(delay=DELAY, loss=0.005), seconds=6)
    tx_high, _, _ = simulate(LinkProfile(delay=DELAY, loss=0.1), seconds=6)
    assert tx_high["loss_estimate"] > 0.05 > tx_low["loss_estimate"]
    assert tx_high["fec_packets"] > 1.5 * tx_low["fec_packets"]


def test_tampered_packets_are_dropped_counted_and_repaired() -> None:
    rng = random.Random(5)

    def tamper(data: bytes) -> bytes:
        if rng.random() < 0.02:
            b = bytearray(data)
            b[rng.randrange(len(b))] ^= 0x40
            return bytes(b)
        return data

    tx, rx, _ = simulate(LinkProfile(delay=DELAY), seconds=6, tamper=tamper)
    assert rx["dropped"].get("srtp-auth", 0) > 10
    assert rx["frames_complete"] == tx["frames_sent"] and rx["frames_corrupt"] == 0


def test_duplicates_from_the_network_are_dropped() -> None:
    tx, rx, _ = simulate(LinkProfile(delay=DELAY, duplicate=0.05), seconds=4)
    assert rx["dropped"].get("srtp-replay", 0) > 20  # SRTP's replay window sees them first
    assert rx["frames_complete"] == tx["frames_sent"]


def test_plain_rtp_mode_dedupes_by_sequence() -> None:
    cfg_tx, cfg_rx = SenderConfig(srtp=False), ReceiverConfig(srtp=False)
    tx, rx, _ = simulate(LinkProfile(delay=DELAY, duplicate=0.05, loss=0.02), 4, cfg_tx, cfg_rx)
    assert rx["duplicates"] > 20 and rx["frames_complete"] == tx["frames_sent"]


def _pair(now: float) -> tuple[SenderSession, ReceiverSession]:
    return SenderSession(KEY, SenderConfig(), now), ReceiverSession(KEY, ReceiverConfig(), now)


def test_roaming_rekey_reconnect_and_strangers() -> None:
    now = 1.8e9
    tx, rx = _pair(now)
    rx.on_rtcp(tx.report(now), ("10.0.0.5", 5001), now)  # before any key id: held, then used
    for i in range(10):
        for d in tx.send_frame(b"frame %d" % i * 100, i == 0, now):
            rx.on_rtp(d, ("10.0.0.5", 5000), now)
        now += 0.033
    assert rx.peer_rtcp == ("10.0.0.5", 5001)
    tx.config.rekey_interval = 0.0  # the next frame moves to the next epoch
    for i in range(10, 20):  # the robot moved to another access point: a new address
        for d in tx.send_frame(b"frame %d" % i * 100, False, now):
            rx.on_rtp(d, ("10.0.9.7", 6000), now)
        now += 0.033
    assert rx.srtp is not None and rx.srtp.epoch >= 1 and rx.counts["address_changes"] == 1
    # A packet authenticated with the device key but from an SSRC not of this session.
    stranger = SrtpEndpoint(KEY, SENDER, salt=tx.salt)
    stranger.rekey(tx.salt, tx.epoch)  # the live key id (older epochs are refused earlier)
    p = RtpPacket(96, 1, 1, 0x1234, b"x", extensions={KEY_ID_EXTENSION: stranger.current_key_id})
    rx.on_rtp(stranger.protect(p.serialize()), ("10.0.9.7", 6000), now)
    # An outsider without the key, and garbage.
    outsider = SenderSession(os.urandom(32), SenderConfig(), now)
    for d in outsider.send_frame(b"evil" * 100, True, now):
        rx.on_rtp(d, ("192.0.2.1", 9), now)
    rx.on_rtp(b"\x00" * 7, ("192.0.2.1", 9), now)
    rx.poll(now + 1)
    # Reconnect: a new sender session (a new salt) on the same receiver.
    tx2 = SenderSession(KEY, SenderConfig(), now)
    for i in range(5):
        for d in tx2.send_frame(b"again %d" % i * 100, i == 0, now):
            rx.on_rtp(d, ("10.0.9.7", 6002), now)
        now += 0.033
    stats = rx.finish(now + 1)
    assert stats["frames_complete"] == 25 and stats["frames_lost"] == 0
    assert stats["dropped"]["unknown-ssrc"] == 1
    assert stats["dropped"]["srtp-auth"] >= 1 and stats["dropped"]["rtp-short"] == 1


def test_lip_sync_maps_every_stream_to_capture_time() -> None:
    """Four cameras and the audio start at random RTP timestamps and clocks; their SRs map
    frames captured at the same instant to the same wall-clock time."""
    t0 = 1.8e9
    rng = random.Random(2)
    clocks = {}
    for name, rate in [
        ("cam1", 90_000),
        ("cam2", 90_000),
        ("cam3", 90_000),
        ("cam4", 90_000),
        ("audio", 48_000),
    ]:
        base = rng.randrange(2**32)
        sr_at = t0 + rng.uniform(0, 2)
        clock = MediaClock(rate)
        clock.update(ntp_from_unix(sr_at), (base + round((sr_at - t0) * rate)) & 0xFFFFFFFF)
        clocks[name] = (clock, base, rate)
    capture = t0 + 5.0
    for clock, base, rate in clocks.values():
        ts = (base + round(5.0 * rate)) & 0xFFFFFFFF
        assert abs((clock.capture_time(ts) or 0) - capture) < 0.0005
    offsets = playout_offsets({"cam1": -0.05, "cam2": -0.02, "audio": -0.01})
    assert offsets == pytest.approx({"cam1": 0.0, "cam2": 0.03, "audio": 0.04})


def test_caller_indices_capture_times_and_the_announced_salt() -> None:
    """The sender numbers frames with the caller's index (mod 2^16) and stamps its capture
    time; the receiver of an announced salt extends the numbers around ``first_index``,
    maps capture times through the SR, and drops another session of the same robot before
    it touches anything."""
    now = 1.8e9
    salt = os.urandom(8)
    got: list[ReceivedFrame] = []
    tx = SenderSession(KEY, SenderConfig(), now, salt=salt)
    rx = ReceiverSession(
        KEY, ReceiverConfig(), now, salt=salt, first_index=70_000, on_frame=got.append
    )
    stale = SenderSession(KEY, SenderConfig(), now)  # the same robot, another session
    rx.on_rtcp(tx.report(now), ("10.0.0.5", 5001), now)  # used at once: the salt is known
    assert rx.peer_rtcp == ("10.0.0.5", 5001)
    indices, captured, strays = [70_000, 70_001, 70_003, 70_004, 70_010], [], 0
    for index in indices:
        captured.append(now - 0.01)
        for d in tx.send_frame(b"%d" % index * 500, index == 70_000, now, index, now - 0.01):
            rx.on_rtp(d, ("10.0.0.5", 5000), now)
        for d in stale.send_frame(b"stale" * 100, True, now):
            rx.on_rtp(d, ("192.0.2.9", 7000), now)
            strays += 1
        rx.poll(now)
        now += 0.033
    assert [f.index for f in got] == indices
    assert [f.data for f in got] == [b"%d" % i * 500 for i in indices]
    assert got[0].key and not any(f.key for f in got[1:]) and all(f.on_time for f in got)
    for frame, when in zip(got, captured, strict=True):
        assert frame.capture_time is not None and abs(frame.capture_time - when) < 1e-4
    assert rx.peer_rtp == ("10.0.0.5", 5000) and rx.counts["address_changes"] == 0
    stats = rx.finish(now)
    assert stats["dropped"] == {"unexpected-salt": strays}
    assert stats["frames_complete"] == 5 and stats["frames_lost"] == 0
    assert rx.delivery() == {"frames_delivered": 5, "frames_skipped": 6, "consumer_errors": 0}


def test_a_failing_consumer_is_counted_once_logged_and_ignored(
    caplog: pytest.LogCaptureFixture,
) -> None:
    now = 1.8e9

    def broken(frame: ReceivedFrame) -> None:
        raise RuntimeError("queue full")

    tx = SenderSession(KEY, SenderConfig(), now)
    rx = ReceiverSession(KEY, ReceiverConfig(), now, on_frame=broken)
    caplog.set_level(logging.ERROR)
    for i in range(5):
        for d in tx.send_frame(b"f%d" % i * 300, i == 0, now):
            rx.on_rtp(d, ("10.0.0.5", 5000), now)
        rx.poll(now)
        now += 0.033
    stats = rx.finish(now)
    assert stats["frames_complete"] == 5 and rx.delivery()["consumer_errors"] == 5
    assert len([r for r in caplog.records if "consumer failed" in r.getMessage()]) == 1


def test_the_latency_sample_is_bounded() -> None:
    sample = Reservoir(size=100, seed=1)
    for i in range(10_000):
        sample.add(i / 10_000)
    assert len(sample) == 100 and sample.seen == 10_000
    median = sample.quantile(0.5)
    assert median is not None and 0.35 < median < 0.65
    assert Reservoir().quantile(0.5) is None


class _DeafStream(SyntheticStream):
    """A source that never makes a key frame when asked (only its scheduled ones)."""

    def next(self, capture_time: float, key: bool | None = None) -> tuple[bytes, bool]:
        return super().next(capture_time, None)


def _pli_run(
    stream: SyntheticStream,
) -> tuple[dict[str, Any], dict[str, Any], list[tuple[int, bool, str]]]:
    # no repair, so a lost packet loses its frame; no scheduled key frame after the first
    link = LinkProfile(delay=DELAY, loss=0.004)
    tx, rx, frames = simulate(link, 20, SenderConfig(fec="off", nack=False), stream=stream)
    return tx, rx, [(f.number, f.key, fate) for f, fate in frames]


def test_a_lost_frame_brings_a_key_frame_through_pli() -> None:
    """The PLI loop at session level: the receiver's jitter buffer gives a frame up, sends a
    PLI, the sender's next frame is a key frame, and the stream is decodable again."""
    tx, rx, frames = _pli_run(SyntheticStream(gop=100_000, bitrate=1e6))
    lost = [n for n, _, fate in frames if fate == "lost"]
    keys = [n for n, key, _ in frames if key]
    last = frames[-1][0]
    assert len(lost) >= 5 and rx["plis_sent"] >= 5
    assert tx["key_frame_requests"] >= 0.8 * rx["plis_sent"]  # a PLI may itself be lost
    # every loss is answered by a key frame within ~0.4 s (12 frames at 30/s) ...
    for n in lost:
        if n < last - 12:
            assert any(n < k <= n + 12 for k in keys), (n, keys)
    # ... and every key frame after the first answers a loss
    assert keys[0] == 0 and all(any(k - 12 <= n < k for n in lost) for k in keys[1:]), keys
    # the same link with a source deaf to PLIs: the losses stay unanswered
    _, deaf_rx, deaf = _pli_run(_DeafStream(gop=100_000, bitrate=1e6))
    assert deaf_rx["plis_sent"] >= 5 and [n for n, key, _ in deaf if key] == [0]
