"""Hostile traffic into live sessions: garbage, floods and forged packets are dropped and
counted while the real stream carries on; nothing raises."""

from __future__ import annotations

import os
import random

from hypothesis import given, settings
from hypothesis import strategies as st

from shared.protocol.rtp import RtpPacket
from shared.protocol.session import ReceiverConfig, ReceiverSession, SenderConfig, SenderSession

from .harness import KEY
from .test_malformed import GOOD_RTCP, GOOD_RTP

NOW = 1.8e9


@settings(max_examples=300, deadline=None)
@given(
    st.lists(
        st.one_of(st.binary(max_size=300), st.sampled_from([GOOD_RTP, GOOD_RTCP])), max_size=20
    )
)
def test_sessions_never_raise_on_garbage(datagrams: list[bytes]) -> None:
    for srtp in (True, False):
        rx = ReceiverSession(KEY, ReceiverConfig(srtp=srtp), NOW)
        tx = SenderSession(KEY, SenderConfig(srtp=srtp), NOW)
        for i, d in enumerate(datagrams):
            rx.on_rtp(d, ("192.0.2.1", 1), NOW + i * 0.001)
            rx.on_rtcp(d, ("192.0.2.1", 2), NOW + i * 0.001)
            tx.on_rtcp(d, NOW + i * 0.001)
        rx.poll(NOW + 1)
        rx.finish(NOW + 2)


def test_plain_mode_forged_fields_are_refused() -> None:
    """Without SRTP (test-only mode) every field reaches the parsers: all must hold."""
    rx = ReceiverSession(KEY, ReceiverConfig(srtp=False), NOW)
    tx = SenderSession(KEY, SenderConfig(srtp=False), NOW)
    for d in tx.send_frame(b"x" * 3000, True, NOW):
        rx.on_rtp(d, ("10.0.0.1", 1), NOW)
    s = tx.ssrcs
    kid = {1: tx.salt + b"\x00\x00"}
    forged = [
        RtpPacket(96, 7, 0, s.media, b"\x40\x00", extensions=kid),  # truncated fragment header
        RtpPacket(97, 8, 0, s.rtx, b"\x01", extensions=kid),  # RTX without OSN
        RtpPacket(118, 9, 0, s.fec, b"\x40\x05\x02\x07" + bytes(20), extensions=kid),  # index >= m
        RtpPacket(
            118,
            10,
            0,
            s.fec,
            bytes([0x40, 4, 2, 0, 0, 0, 0, 0]) + b"\x00\x00\x00\x01" + bytes(9),
            extensions=kid,
        ),
        RtpPacket(55, 11, 0, s.media, b"\x40" + bytes(10), extensions=kid),  # wrong payload type
        RtpPacket(96, 12, 0, s.media, b"\x40" + bytes(10)),  # no key id
    ]
    for p in forged:
        rx.on_rtp(p.serialize(), ("10.0.0.1", 1), NOW)
    stats = rx.finish(NOW + 1)
    assert stats["frames_complete"] == 1
    assert stats["dropped"] == {
        "au-short": 1,
        "rtx-short": 1,
        "fec-block": 1,
        "fec-ssrc": 1,
        "payload-type": 1,
        "srtp-key-id": 1,
    }


def test_flood_while_streaming() -> None:
    """50 000 junk and forged datagrams interleaved with a real 3 s stream."""
    rng = random.Random(9)
    rx = ReceiverSession(KEY, ReceiverConfig(), NOW)
    tx = SenderSession(KEY, SenderConfig(), NOW)
    outsider = SenderSession(os.urandom(32), SenderConfig(), NOW)
    now = NOW
    for i in range(90):
        for d in tx.send_frame(rng.randbytes(8000), i % 30 == 0, now):
            rx.on_rtp(d, ("10.0.0.1", 1), now)
        for _ in range(300):
            rx.on_rtp(rng.randbytes(rng.randrange(0, 1400)), ("203.0.113.9", 7), now)
        for d in outsider.send_frame(rng.randbytes(4000), True, now):
            for _ in range(6):
                rx.on_rtp(d, ("203.0.113.9", 7), now)
        rx.poll(now)
        now += 1 / 30
    stats = rx.finish(now + 1)
    assert stats["frames_complete"] == 90 and stats["frames_lost"] == 0
    assert sum(stats["dropped"].values()) > 25_000
    assert rx.peer_rtp == ("10.0.0.1", 1)  # the flood never took over the session's address
