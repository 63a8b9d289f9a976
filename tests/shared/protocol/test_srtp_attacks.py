"""What an attacker on the hospital network tried against the SRTP sessions (issue 13), as
regressions on the sans-IO sessions in virtual time: no key and index is ever used twice for
sending, forged packets change nothing, replays of an earlier session or an evicted key id
are refused, epochs never wrap, forged key ids cannot buy key derivations in bulk."""

from __future__ import annotations

import pylibsrtp

from shared.protocol.session import ReceiverConfig, ReceiverSession, SenderConfig, SenderSession
from shared.protocol.srtp import PROFILES, RECEIVER, master_key

from .harness import KEY

T0 = 1.8e9
FPS = 30
ROBOT_RTP, ROBOT_RTCP = ("10.0.0.5", 5000), ("10.0.0.5", 5001)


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
