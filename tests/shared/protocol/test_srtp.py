"""SRTP keyed from the device key: tampered, replayed and wrong-key packets are dropped and
counted; rekeying and reconnecting need no handshake."""

from __future__ import annotations

import os

import pytest

from shared.protocol.rtcp import ReceiverReport, SenderReport, parse_compound
from shared.protocol.rtp import RtpPacket, parse_rtp
from shared.protocol.srtp import (
    KEY_ID_EXTENSION,
    PROFILES,
    RECEIVER,
    SENDER,
    SrtpEndpoint,
    key_id,
    master_key,
    session_ssrcs,
)

KEY = bytes(range(32))


def _packet(tx: SrtpEndpoint, seq: int) -> bytes:
    p = RtpPacket(96, seq, 1000 + seq, 1234, b"secret payload %d" % seq)
    p.extensions[KEY_ID_EXTENSION] = tx.current_key_id
    return tx.protect(p.serialize())


@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_round_trip_tamper_replay_wrong_key(profile: str) -> None:
    tx = SrtpEndpoint(KEY, SENDER, profile)
    rx = SrtpEndpoint(KEY, RECEIVER, profile)
    data = _packet(tx, 1)
    assert b"secret" not in data
    plain, salt, epoch = rx.unprotect(data) or (b"", b"", -1)
    assert parse_rtp(plain).payload == b"secret payload 1" and (salt, epoch) == (tx.salt, 0)
    assert rx.unprotect(data) is None  # replay
    flipped = bytearray(_packet(tx, 2))
    flipped[-20] ^= 1
    assert rx.unprotect(bytes(flipped)) is None  # tampered payload
    header = bytearray(_packet(tx, 3))
    header[3] ^= 1  # the sequence number: covered by the tag too
    assert rx.unprotect(bytes(header)) is None
    stranger = SrtpEndpoint(os.urandom(32), SENDER, profile, salt=tx.salt)
    assert rx.unprotect(_packet(stranger, 4)) is None  # wrong device key, same key id
    assert rx.unprotect(b"\x80" + bytes(20)) is None  # not SRTP at all
    assert rx.dropped == {"srtp-replay": 1, "srtp-auth": 3, "srtp-key-id": 1}
    assert rx.unprotect(_packet(tx, 5)) is not None  # and the stream carries on


def test_rekey_and_feedback_both_ways() -> None:
    tx = SrtpEndpoint(KEY, SENDER)
    rx = SrtpEndpoint(KEY, RECEIVER)
    assert rx.unprotect(_packet(tx, 1)) is not None
    assert rx.ready  # the receiver answers with keys of the key id it saw
    fb = rx.protect_rtcp(ReceiverReport(9).serialize())
    assert parse_compound(tx.unprotect_rtcp(fb) or b"") == [ReceiverReport(9)]
    tx.next_epoch()
    assert rx.unprotect(_packet(tx, 2)) is not None and rx.epoch == 1
    fb = rx.protect_rtcp(ReceiverReport(10).serialize())
    assert parse_compound(tx.unprotect_rtcp(fb) or b"") == [ReceiverReport(10)]
    sr = tx.protect_rtcp(SenderReport(1, 2, 3, 4, 5).serialize())
    assert parse_compound(rx.unprotect_rtcp(sr) or b"") == [SenderReport(1, 2, 3, 4, 5)]
    assert rx.unprotect_rtcp(sr) is None and rx.dropped["srtp-replay"] == 1


def test_forged_key_ids_do_not_evict_the_real_one() -> None:
    tx = SrtpEndpoint(KEY, SENDER)
    rx = SrtpEndpoint(KEY, RECEIVER)
    assert rx.unprotect(_packet(tx, 1)) is not None
    for _ in range(10):
        forged = SrtpEndpoint(os.urandom(32), SENDER)
        assert rx.unprotect(_packet(forged, 7)) is None
    assert rx.unprotect(_packet(tx, 2)) is not None
    assert rx.salt == tx.salt


def test_derivations_are_separated() -> None:
    salt = b"\x01" * 8
    a = master_key(KEY, salt, 0, SENDER, "aes-128-gcm")
    assert len(a) == 28 and len(master_key(KEY, salt, 0, SENDER, "aes-cm-128-hmac-sha1-80")) == 30
    assert a != master_key(KEY, salt, 0, RECEIVER, "aes-128-gcm")
    assert a != master_key(KEY, salt, 1, SENDER, "aes-128-gcm")
    assert a != master_key(KEY, b"\x02" * 8, 0, SENDER, "aes-128-gcm")
    s = session_ssrcs(KEY, salt)
    assert len({s.media, s.rtx, s.fec, s.feedback}) == 4
    assert key_id(salt, 258)[-2:] == b"\x01\x02"
    with pytest.raises(ValueError):
        SrtpEndpoint(b"short", SENDER)
