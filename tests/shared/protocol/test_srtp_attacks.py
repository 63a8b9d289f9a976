"""What an attacker on the hospital network tried against the SRTP sessions (issue 13), as
regressions on the sans-IO sessions in virtual time: no key and index is ever used twice for
sending, forged packets change nothing, replays of an earlier session or an evicted key id
are refused, epochs never wrap, forged key ids cannot buy key derivations in bulk."""

from __future__ import annotations

import os
from collections import Counter

import pylibsrtp
from pytest import MonkeyPatch

from shared.protocol import srtp
from shared.protocol.rtp import RtpPacket, peek_header
from shared.protocol.session import ReceiverConfig, ReceiverSession, SenderConfig, SenderSession
from shared.protocol.srtp import (
    KEY_ID_EXTENSION,
    PROFILES,
    RECEIVER,
    SENDER,
    key_id,
    master_key,
    split_key_id,
)

from .harness import KEY

T0 = 1.8e9
FPS = 30
ROBOT_RTP, ROBOT_RTCP = ("10.0.0.5", 5000), ("10.0.0.5", 5001)
ATTACKER = ("203.0.113.9", 4444)


def _feedback_key(data: bytes, salt: bytes, epochs: range) -> tuple[int, int]:
    """(epoch, SRTCP index) of one of the receiver's feedback datagrams (AES-128-GCM: the
    E flag and the 31-bit index are the last four bytes), found by trying each epoch's key
    in a fresh context."""
    for epoch in epochs:
        policy = pylibsrtp.Policy(
            key=master_key(KEY, salt, epoch, RECEIVER, "aes-128-gcm"),
            ssrc_type=pylibsrtp.Policy.SSRC_ANY_INBOUND,
            srtp_profile=PROFILES["aes-128-gcm"][0],
        )
        try:
            pylibsrtp.Session(policy).unprotect_rtcp(data)
        except pylibsrtp.Error:
            continue
        return epoch, int.from_bytes(data[-4:], "big") & 0x7FFFFFFF
    raise AssertionError("feedback under no key of the session")


def test_a_delayed_packet_of_the_previous_epoch_never_reuses_a_feedback_key() -> None:
    """Finding 1: one packet of epoch 0 arriving after the rekey to epoch 1 sent the receiver
    back to epoch 0 with a fresh outbound context: SRTCP index 1 again under a used key."""
    now = T0
    tx = SenderSession(KEY, SenderConfig(), now)
    rx = ReceiverSession(KEY, ReceiverConfig(), now)
    rx.on_rtcp(tx.report(now), ROBOT_RTCP, now)
    feedback: list[bytes] = []
    held: list[bytes] = []
    for i in range(60):
        if i == 30:
            tx.config.rekey_interval = 0.0  # this frame moves to epoch 1
        datagrams = tx.send_frame(b"frame %d " % i * 60, i == 0, now)
        tx.config.rekey_interval = 600.0
        if i == 29:
            held.append(datagrams.pop())  # its last packet (epoch 0) is delayed ...
        for d in datagrams:
            rx.on_rtp(d, ROBOT_RTP, now)
        if i == 30:
            assert tx.epoch == 1
            for d in held:  # ... and arrives after the first packets of epoch 1,
                rx.on_rtp(d, ROBOT_RTP, now)
            feedback.extend(rx.key_frame_request(now))  # just before a PLI goes out
        feedback.extend(rx.poll(now))
        now += 1 / FPS
    feedback.extend(rx.poll(now + 0.3))
    keys = [_feedback_key(d, tx.salt, range(2)) for d in feedback]
    assert len(keys) >= 8
    assert len(set(keys)) == len(keys), f"an (epoch, SRTCP index) used twice: {keys}"
    first_epoch_1 = next(n for n, (epoch, _) in enumerate(keys) if epoch == 1)
    assert all(epoch == 1 for epoch, _ in keys[first_epoch_1:]), keys  # never back to epoch 0
    stats = rx.finish(now + 1)
    assert stats["frames_complete"] == 60 and stats["frames_lost"] == 0


def _stream(
    tx: SenderSession,
    rx: ReceiverSession,
    now: float,
    frames: int,
    addr: tuple[str, int],
    capture: list[tuple[bool, bytes]] | None = None,
) -> float:
    """``frames`` frames from ``tx`` at ``addr``, an SR (RTCP at the next port) before and
    after them; the receiver polls after each frame. Returns the time after them. With
    ``capture``, the attacker on the path records every datagram too, as (RTCP?, data)."""
    rtcp_addr = (addr[0], addr[1] + 1)

    def report() -> None:
        sr = tx.report(now)
        rx.on_rtcp(sr, rtcp_addr, now)
        if capture is not None:
            capture.append((True, sr))

    report()
    for i in range(frames):
        for d in tx.send_frame(b"%s %d " % (tx.salt.hex().encode(), i) * 40, i == 0, now):
            rx.on_rtp(d, addr, now)
            if capture is not None:
                capture.append((False, d))
        rx.poll(now)
        now += 1 / FPS
    report()
    return now


def _replay(rx: ReceiverSession, recording: list[tuple[bool, bytes]], now: float) -> None:
    for is_rtcp, d in recording:
        if is_rtcp:
            rx.on_rtcp(d, (ATTACKER[0], ATTACKER[1] + 1), now)
        else:
            rx.on_rtp(d, ATTACKER, now)


def test_a_retired_salt_never_comes_back() -> None:
    """Finding 3: after a reconnect (a new salt), packets of the earlier session that the
    receiver never saw (the attacker held them back) replaced the live stream, and the
    earlier session's SR moved the feedback to the attacker."""
    now = T0
    rx = ReceiverSession(KEY, ReceiverConfig(), now)
    old = SenderSession(KEY, SenderConfig(), now)
    now = _stream(old, rx, now, 10, ROBOT_RTP)
    withheld = [(True, old.report(now))]
    withheld += [(False, d) for d in old.send_frame(b"never delivered " * 40, True, now)]
    new = SenderSession(KEY, SenderConfig(), now)  # the robot reconnects from a new address
    moved = ("10.0.0.6", 6000)
    now = _stream(new, rx, now, 10, moved)
    assert rx.stream is not None and rx.stream.salt == new.salt
    assert rx.counts["sessions"] == 1 and rx.peer_rtcp == ("10.0.0.6", 6001)
    _replay(rx, withheld + withheld[:1], now)  # the SR again once the old keys are back
    assert rx.stream.salt == new.salt, "the earlier session took the stream back"
    assert rx.counts["sessions"] == 1
    assert rx.peer_rtp == moved and rx.peer_rtcp == ("10.0.0.6", 6001)
    now = _stream(new, rx, now, 5, moved)  # and the live session carries on
    stats = rx.finish(now + 1)
    assert stats["frames_complete"] == 25 and stats["frames_lost"] == 0
    assert stats["dropped"].get("srtp-retired-salt", 0) == len(withheld) - 1


def test_a_replayed_earlier_session_is_refused_after_its_keys_aged_out() -> None:
    """Finding 3: a recording of an earlier session, replayed once the receiver had cached
    a few newer key ids (the rekeys of the live session), was accepted as new: the stream
    went back to the earlier salt and the replayed SR moved the feedback destination."""
    now = T0
    rx = ReceiverSession(KEY, ReceiverConfig(), now)
    old = SenderSession(KEY, SenderConfig(), now)
    recording: list[tuple[bool, bytes]] = []
    now = _stream(old, rx, now, 10, ROBOT_RTP, capture=recording)
    new = SenderSession(KEY, SenderConfig(rekey_interval=600.0), now)
    for _ in range(5):  # 40 minutes of the live session: epochs 0 to 4
        now = _stream(new, rx, now, 3, ROBOT_RTP)
        now += 600.0
    assert new.epoch == 4 and rx.stream is not None and rx.stream.salt == new.salt
    sessions = rx.counts["sessions"]
    _replay(rx, recording + recording[:1], now)
    assert rx.stream.salt == new.salt, "the replayed session took the stream"
    assert rx.counts["sessions"] == sessions
    assert rx.peer_rtp == ROBOT_RTP and rx.peer_rtcp == ROBOT_RTCP
    now = _stream(new, rx, now, 3, ROBOT_RTP)
    stats = rx.finish(now + 1)
    assert stats["frames_complete"] == 28 and stats["frames_lost"] == 0


def test_an_announced_salt_holds_for_rtcp_too() -> None:
    """Finding 3, with the control channel: the receiver of an announced salt takes no SR of
    another session of the same robot (not before its RTP, not after), so feedback stays."""
    now = T0
    live = SenderSession(KEY, SenderConfig(), now)
    stale = SenderSession(KEY, SenderConfig(), now)
    rx = ReceiverSession(KEY, ReceiverConfig(), now, salt=live.salt)
    rx.on_rtcp(stale.report(now), ATTACKER, now)
    assert rx.peer_rtcp is None
    now = _stream(live, rx, now, 5, ROBOT_RTP)
    stray: list[tuple[bool, bytes]] = []
    _stream(stale, ReceiverSession(KEY, ReceiverConfig(), now), now, 3, ATTACKER, stray)
    _replay(rx, stray, now)
    assert rx.peer_rtp == ROBOT_RTP and rx.peer_rtcp == ROBOT_RTCP
    assert rx.stream is not None and rx.stream.salt == live.salt
    stats = rx.finish(now + 1)
    assert stats["frames_complete"] == 5
    assert stats["dropped"]["unexpected-salt"] == sum(1 for r, _ in stray if not r)


def _forged(salt: bytes, epoch: int, seq: int) -> bytes:
    """An SRTP-looking packet with the key id ``(salt, epoch)`` and a random tag."""
    kid = {KEY_ID_EXTENSION: key_id(salt, epoch)}
    p = RtpPacket(96, seq, 0, 0x1234, os.urandom(40), extensions=kid)
    return p.serialize() + os.urandom(16)


def test_a_forged_key_id_never_evicts_a_real_one() -> None:
    """Finding 2: with four real key ids cached (epochs 0 to 3), one packet of a random key
    id evicted epoch 0 before its tag was checked; a replay of an epoch-0 packet then met a
    fresh replay window and was accepted (and moved the peer address)."""
    now = T0
    tx = SenderSession(KEY, SenderConfig(rekey_interval=600.0), now)
    rx = ReceiverSession(KEY, ReceiverConfig(), now)
    recording: list[tuple[bool, bytes]] = []
    for epoch in range(4):
        now = _stream(tx, rx, now, 3, ROBOT_RTP, recording if epoch == 0 else None)
        now += 600.0
    assert tx.epoch == 3
    before = rx.stats()["dropped"]
    rx.on_rtp(_forged(os.urandom(8), 7, 1), ATTACKER, now)  # a random salt
    rx.on_rtp(_forged(tx.salt, 0x4242, 2), ATTACKER, now)  # the live salt, a random epoch
    assert rx.peer_rtp == ROBOT_RTP
    media = [d for is_rtcp, d in recording if not is_rtcp]
    _replay(rx, [(False, media[0]), (True, recording[0][1])], now)
    dropped = Counter(rx.stats()["dropped"]) - Counter(before)
    assert rx.counts["duplicates"] == 0, "a replayed packet got past SRTP"
    assert dropped["srtp-replay"] == 2 and dropped["srtp-auth"] == 2, dropped
    assert rx.peer_rtp == ROBOT_RTP and rx.peer_rtcp == ROBOT_RTCP
    now = _stream(tx, rx, now, 3, ROBOT_RTP)
    stats = rx.finish(now + 1)
    assert stats["frames_complete"] == 15 and stats["frames_lost"] == 0


def _epoch(datagram: bytes) -> int:
    return split_key_id(peek_header(datagram)[1][KEY_ID_EXTENSION])[1]


def test_the_epoch_never_wraps() -> None:
    """Finding 4: the 16-bit epoch went from 0xFFFF back to 0 (about 455 days of 10-minute
    rekeys), the keys of epoch 0 again under a fresh SRTP index. The sender stops rekeying
    at the last epoch (carrying on under it: no key id is ever used twice) and asks for a
    new session (a new salt), well before."""
    now = T0
    tx = SenderSession(KEY, SenderConfig(rekey_interval=600.0), now)
    rx = ReceiverSession(KEY, ReceiverConfig(), now)
    now = _stream(tx, rx, now, 3, ROBOT_RTP)
    early = tx.stats()
    assert tx.srtp is not None  # 455 days later (65 533 rekeys, fast-forwarded):
    tx.srtp.rekey(tx.salt, 0xFFFD)
    tx.epoch = 0xFFFD
    epochs = []
    for i in range(4):
        now += 600.0
        datagrams = tx.send_frame(b"late %d " % i * 40, i == 0, now)
        epochs.append(_epoch(datagrams[0]))
        for d in datagrams:
            rx.on_rtp(d, ROBOT_RTP, now)
        rx.poll(now)
    assert epochs == [0xFFFE, 0xFFFF, 0xFFFF, 0xFFFF], [hex(e) for e in epochs]
    stats = tx.stats()
    assert not early["new_session_needed"] and stats["new_session_needed"]
    assert stats["rekeys_refused"] == 2
    assert rx.finish(now + 1)["frames_complete"] == 7


def test_forged_key_ids_cannot_buy_key_derivations_in_bulk(monkeypatch: MonkeyPatch) -> None:
    """Finding 5: every packet of an unknown key id cost a key derivation (about 7 bad tags'
    worth of CPU). 2 000 forged key ids in 2 s of virtual time, from one host (any port),
    buy only a few; the real robot's new session and its two rekeys are derived at once."""
    now = T0
    tx = SenderSession(KEY, SenderConfig(rekey_interval=0.9), now)
    real = []
    for i in range(60):
        real.append((now, tx.send_frame(b"real %d " % i * 40, i == 0, now)))
        now += 1 / FPS
    assert tx.epoch == 2
    mine = {(tx.salt, epoch) for epoch in range(3)}
    derived = Counter[str]()
    derive = srtp.master_key

    def counting(device_key: bytes, salt: bytes, epoch: int, direction: str, profile: str) -> bytes:
        if direction == SENDER:  # the receiver's inbound keys (its own are "receiver")
            derived["real" if (salt, epoch) in mine else "forged"] += 1
        return derive(device_key, salt, epoch, direction, profile)

    monkeypatch.setattr(srtp, "master_key", counting)
    rx = ReceiverSession(KEY, ReceiverConfig(), T0)
    forged = 0
    for i, (now, datagrams) in enumerate(real):
        for d in datagrams:
            rx.on_rtp(d, ROBOT_RTP, now)
        for j in range(33):
            salt = os.urandom(8) if j % 2 else tx.salt  # new salts and new epochs alike
            port = 1024 + (i * 33 + j) % 60_000
            rx.on_rtp(_forged(salt, 3 + forged, j), (ATTACKER[0], port), now)
            forged += 1
        rx.poll(now)
    stats = rx.finish(now + 1)
    assert stats["frames_complete"] == 60 and stats["frames_lost"] == 0
    assert derived["real"] == 3, derived  # epochs 0, 1 and 2 of the real session
    assert derived["forged"] <= 12, derived
    assert stats["dropped"].get("srtp-key-limit", 0) >= forged - 12, stats["dropped"]


def test_a_flood_from_the_robots_own_address_does_not_stall_its_rekeys() -> None:
    """The derivation limit is per host, so a spoofer of the robot's address empties the
    robot's bucket; its rekeys still pass: the live salt's next epoch is derived once, kept
    aside, and paced by nothing (forged copies of it cost only a tag check)."""
    now = T0
    tx = SenderSession(KEY, SenderConfig(rekey_interval=0.3), now)
    rx = ReceiverSession(KEY, ReceiverConfig(), now)
    for i in range(60):
        for d in tx.send_frame(b"real %d " % i * 40, i == 0, now):
            rx.on_rtp(d, ROBOT_RTP, now)
        for j in range(20):
            salt = os.urandom(8) if j % 2 else tx.salt
            epoch = tx.epoch + 1 if j % 4 == 0 else 100 + 20 * i + j
            rx.on_rtp(_forged(salt, epoch, j), ROBOT_RTP, now)
        rx.poll(now)
        now += 1 / FPS
    assert tx.epoch >= 4 and rx.srtp is not None and rx.srtp.epoch == tx.epoch
    stats = rx.finish(now + 1)
    assert stats["frames_complete"] == 60 and stats["frames_lost"] == 0
    assert stats["dropped"]["srtp-key-limit"] > 850 and stats["dropped"]["srtp-auth"] >= 300
    assert rx.peer_rtp == ROBOT_RTP
