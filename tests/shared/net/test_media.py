"""The media endpoints on loopback (real UDP): many sessions in one event loop, frame
indices, repair through a lossy relay, the announced salt, closing, a relayed port range."""

from __future__ import annotations

import asyncio
import logging
import os
import random
import socket
import time
from collections import Counter
from collections.abc import Callable

import pytest

from shared.errors import InputError
from shared.net.cli import parse_port_range
from shared.net.media import MediaReceiver, MediaSender, ReceivedFrame
from shared.net.netem import LinkProfile, Relay
from shared.net.udp import free_udp_ports
from shared.protocol.session import ReceiverConfig, SenderConfig, SenderSession

LOOPBACK = "127.0.0.1"
FPS = 30.0

Sent = list[tuple[bytes, bool, float, int]]


def _units(n: int, seed: int) -> list[tuple[bytes, bool]]:
    """``n`` access units of 2-20 kB of random bytes, a key unit every 30."""
    rng = random.Random(seed)
    return [(os.urandom(rng.randrange(2_000, 20_000)), i % 30 == 0) for i in range(n)]


async def _send(
    tx: MediaSender, units: list[tuple[bytes, bool]], indices: list[int], fps: float = FPS
) -> Sent:
    """Send ``units`` at ``fps`` with the given source indices; returns what was sent."""
    await asyncio.sleep(0.05)  # the first sender report reaches the receiver first
    sent: Sent = []
    start = time.time()
    for n, ((au, key), index) in enumerate(zip(units, indices, strict=True)):
        delay = start + n / fps - time.time()
        if delay > 0:
            await asyncio.sleep(delay)
        now = time.time()
        tx.send(au, key, now, index)
        sent.append((au, key, now, index))
    return sent


def _check(got: list[ReceivedFrame], sent: Sent) -> None:
    """Every frame once, in order, with its bytes, index, key flag and capture time."""
    assert [f.index for f in got] == [s[3] for s in sent]
    for frame, (au, key, captured, _) in zip(got, sent, strict=True):
        assert frame.data == au and frame.key == key
        assert frame.capture_time is not None and abs(frame.capture_time - captured) < 0.005
        assert frame.arrival >= captured


async def test_sixteen_sessions_in_one_event_loop() -> None:
    key = os.urandom(32)
    n = int(3 * FPS)
    got: list[list[ReceivedFrame]] = [[] for _ in range(16)]
    receivers = [MediaReceiver((LOOPBACK, 0), key, got[i].append) for i in range(16)]
    for rx in receivers:
        await rx.start()
    senders = [MediaSender((LOOPBACK, rx.ports[0]), key) for rx in receivers]
    for tx in senders:
        await tx.start()
    runs = [_send(tx, _units(n, seed=i), list(range(n))) for i, tx in enumerate(senders)]
    sent = await asyncio.gather(*runs)
    async with asyncio.timeout(4):
        await asyncio.gather(*(tx.aclose(drain=0.3) for tx in senders))
        await asyncio.gather(*(rx.ended.wait() for rx in receivers))
        await asyncio.gather(*(rx.aclose() for rx in receivers))
    assert len({rx.ports for rx in receivers}) == 16
    for i, rx in enumerate(receivers):
        _check(got[i], sent[i])
        stats = rx.stats()
        assert stats["bye"] and stats["frames_lost"] == 0 and stats["consumer_errors"] == 0
        assert stats["frames_delivered"] == n == senders[i].stats()["frames_sent"]


async def test_indices_survive_a_start_at_70000_and_gaps() -> None:
    """16-bit frame numbers extend around ``first_index``; skipped source frames (also
    across a 2^16 boundary) are neither lost nor a stall."""
    key = os.urandom(32)
    rng = random.Random(3)
    straight = list(range(70_000, 70_060))
    gappy, index = [], 131_040
    while len(gappy) < 60:
        gappy.append(index)
        index += rng.choice([1, 1, 2, 5])  # crosses 131072 = 2 * 65536 on the way
    arrived: dict[int, float] = {}

    def collect(into: list[ReceivedFrame]) -> Callable[[ReceivedFrame], None]:
        def consume(frame: ReceivedFrame) -> None:
            arrived[frame.index] = time.time()
            into.append(frame)

        return consume

    got_a: list[ReceivedFrame] = []
    got_b: list[ReceivedFrame] = []
    rx_a = MediaReceiver((LOOPBACK, 0), key, collect(got_a), first_index=70_000)
    rx_b = MediaReceiver((LOOPBACK, 0), key, collect(got_b), first_index=131_040)
    async with rx_a, rx_b:
        async with (
            MediaSender((LOOPBACK, rx_a.ports[0]), key) as tx_a,
            MediaSender((LOOPBACK, rx_b.ports[0]), key) as tx_b,
        ):
            sent_a, sent_b = await asyncio.gather(
                _send(tx_a, _units(60, 1), straight), _send(tx_b, _units(60, 2), gappy)
            )
            await asyncio.sleep(0.1)
            await asyncio.gather(tx_a.aclose(0.1), tx_b.aclose(0.1))
    _check(got_a, sent_a)
    _check(got_b, sent_b)
    for _, _, captured, idx in sent_b:  # a gap does not hold the next frame back
        assert arrived[idx] - captured < 0.1
    stats = rx_b.stats()
    assert stats["frames_lost"] == 0 and stats["frames_complete"] == 60
    assert stats["frames_skipped"] == gappy[-1] - gappy[0] + 1 - 60


async def test_lossy_relay_every_frame_once() -> None:
    key = os.urandom(32)
    port = free_udp_ports(4)
    n = int(3 * FPS)
    got: list[ReceivedFrame] = []
    link = LinkProfile(name="random-5", loss=0.05, delay=0.01)
    async with (
        MediaReceiver((LOOPBACK, port), key, got.append) as rx,
        Relay((LOOPBACK, port + 2), (LOOPBACK, port), link, seed=5) as relay,
    ):
        async with MediaSender((LOOPBACK, port + 2), key) as tx:
            sent = await _send(tx, _units(n, 7), list(range(n)))
            await tx.aclose(drain=0.5)
        async with asyncio.timeout(2):
            await rx.ended.wait()
    _check(got, sent)
    assert not [i for i, c in Counter(f.index for f in got).items() if c > 1]
    stats, sender = rx.stats(), tx.stats()
    assert stats["packets_lost_before_repair"] > 0.02 * stats["packets_expected"]
    assert stats["packets_recovered_fec"] > 0 and sender["rtx_packets"] > 0
    assert stats["frames_lost"] == 0
    assert relay.stats()["rtp"]["forward"]["lost"] > 0


async def test_an_idle_session_polls_for_its_reports_only() -> None:
    """Between frames nothing is open: the poll timer sleeps until the next receiver
    report (not every 5 ms); the next frame's first packet brings the polls back (a
    frame with a lost packet is repaired: the lossy relay test, frames 33 ms apart)."""
    key = os.urandom(32)
    got: list[ReceivedFrame] = []
    async with MediaReceiver((LOOPBACK, 0), key, got.append) as rx:
        async with MediaSender((LOOPBACK, rx.ports[0]), key) as tx:
            sent = await _send(tx, _units(3, 1), [0, 1, 2])
            await asyncio.sleep(0.05)
            polls = 0
            poll = rx.session.poll

            def counting(now: float) -> list[bytes]:
                nonlocal polls
                polls += 1
                return poll(now)

            rx.session.poll = counting  # type: ignore[method-assign]
            await asyncio.sleep(0.5)  # idle: two receiver reports (0.25 s), not 100 polls
            assert polls <= 4
            assert not rx.session.busy
            more = await _send(tx, _units(2, 2), [3, 4])
            await tx.aclose(drain=0.2)
        async with asyncio.timeout(2):
            await rx.ended.wait()
    _check(got, sent + more)


async def test_an_announced_salt_ignores_other_sessions() -> None:
    key, salt, other = os.urandom(32), os.urandom(8), os.urandom(8)
    got: list[ReceivedFrame] = []
    async with MediaReceiver((LOOPBACK, 0), key, got.append, salt=salt) as rx:
        async with MediaSender((LOOPBACK, rx.ports[0]), key, salt=other) as stranger:
            await _send(stranger, _units(10, 1), list(range(10)))
            await asyncio.sleep(0.1)
            assert got == [] and rx.peer is None
            assert rx.stats()["dropped"]["unexpected-salt"] > 10
            async with MediaSender((LOOPBACK, rx.ports[0]), key, salt=salt) as robot:
                sent = await _send(robot, _units(10, 2), list(range(10)))
                await asyncio.sleep(0.1)
                peer = rx.peer
                assert peer is not None
                await _send(stranger, _units(5, 3), list(range(10, 15)))  # the old session
                await asyncio.sleep(0.1)
                assert rx.peer == peer  # did not move
                await robot.aclose(0.0)
            await stranger.aclose(0.0)
        assert rx.bye
    _check(got, sent)
    assert rx.stats()["address_changes"] == 0


async def test_closing_never_hangs_is_idempotent_and_flushes() -> None:
    """Frames 2 and 3 are complete but held behind incomplete frame 1 (a long deadline):
    closing the receiver hands them out; frame 1 counts lost."""
    key = os.urandom(32)
    got: list[ReceivedFrame] = []
    config = ReceiverConfig(deadline=10.0, nack=False)
    rx = MediaReceiver((LOOPBACK, 0), key, got.append, config)
    await rx.start()
    tx = SenderSession(key, SenderConfig(fec="off", nack=False), time.time())
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rtp_port, rtcp_port = rx.ports
        raw.sendto(tx.report(time.time()), (LOOPBACK, rtcp_port))
        for i in range(4):
            datagrams = tx.send_frame(os.urandom(3000), i == 0, time.time(), frame=i)
            for d in datagrams[1:] if i == 1 else datagrams:
                raw.sendto(d, (LOOPBACK, rtp_port))
        await asyncio.sleep(0.2)
        assert [f.index for f in got] == [0]
        async with asyncio.timeout(1):
            await asyncio.gather(rx.aclose(), rx.aclose())
            await rx.aclose()
    finally:
        raw.close()
    assert [f.index for f in got] == [0, 2, 3] and all(f.on_time for f in got)
    stats = rx.stats()
    assert stats["frames_lost"] == 1 and stats["frames_complete"] == 3
    assert rx.ended.is_set() and not rx.bye

    # A sender whose receiver is gone, one closed twice at once, one never started.
    lone = MediaSender((LOOPBACK, free_udp_ports(2)), key)
    await lone.start()
    lone.send(b"x" * 5000, True, time.time(), 0)
    async with asyncio.timeout(1):
        await asyncio.gather(lone.aclose(drain=0.2), lone.aclose(drain=0.2))
        await lone.aclose()
        await MediaSender((LOOPBACK, 9), key).aclose()
        await MediaReceiver((LOOPBACK, 0), key, got.append).aclose()
    lone.send(b"late", False, time.time(), 1)  # during shutdown: dropped, counted
    assert lone.stats()["frames_after_close"] == 1
    with pytest.raises(RuntimeError):
        MediaSender((LOOPBACK, 9), key).send(b"x", True, time.time(), 0)


async def test_cancelled_close_still_closes_the_sockets() -> None:
    key = os.urandom(32)
    tx = MediaSender((LOOPBACK, free_udp_ports(2)), key)
    await tx.start()
    closing = asyncio.create_task(tx.aclose(drain=5.0))
    await asyncio.sleep(0.05)
    closing.cancel()
    with pytest.raises(asyncio.CancelledError):
        await closing
    async with asyncio.timeout(0.5):
        await tx.aclose()  # already closed: returns at once


async def test_key_frame_requests_consumer_errors_and_retarget(
    caplog: pytest.LogCaptureFixture,
) -> None:
    key = os.urandom(32)
    asked: list[bool] = []
    got: list[int] = []

    def flaky(frame: ReceivedFrame) -> None:
        if frame.index % 3 == 0:
            raise ValueError("consumer bug")
        got.append(frame.index)

    moved: list[ReceivedFrame] = []
    caplog.set_level(logging.ERROR)
    async with (
        MediaReceiver((LOOPBACK, 0), key, flaky) as rx,
        MediaReceiver((LOOPBACK, 0), key, moved.append, first_index=10) as rx2,
    ):
        tx = MediaSender((LOOPBACK, rx.ports[0]), key, on_key_request=lambda: asked.append(True))
        async with tx:
            await _send(tx, _units(10, 1), list(range(10)))
            await asyncio.sleep(0.05)
            rx.request_key_frame()
            await asyncio.sleep(0.05)
            assert tx.key_frame_requested and asked == [True]
            tx.retarget((LOOPBACK, rx2.ports[0]))  # the server moved the session
            sent = await _send(tx, _units(10, 2), list(range(10, 20)))
            assert not tx.key_frame_requested  # units 10 is a key unit
            await tx.aclose(0.1)
    assert got == [1, 2, 4, 5, 7, 8]
    assert rx.stats()["consumer_errors"] == 4 and rx.stats()["plis_sent"] >= 1
    assert len([r for r in caplog.records if "consumer failed" in r.getMessage()]) == 1
    _check(moved, sent)


async def test_one_relay_for_a_range_of_session_ports() -> None:
    key = os.urandom(32)
    base = free_udp_ports(8)
    got: list[list[ReceivedFrame]] = [[], []]
    link = LinkProfile(delay=0.005)
    async with (
        MediaReceiver((LOOPBACK, base), key, got[0].append) as rx0,
        MediaReceiver((LOOPBACK, base + 2), key, got[1].append) as rx1,
        Relay((LOOPBACK, base + 4), (LOOPBACK, base), link, pairs=2) as relay,
    ):
        async with (
            MediaSender((LOOPBACK, base + 4), key) as tx0,
            MediaSender((LOOPBACK, base + 6), key) as tx1,
        ):
            sent = await asyncio.gather(
                _send(tx0, _units(20, 1), list(range(20))),
                _send(tx1, _units(20, 2), list(range(20))),
            )
            await asyncio.gather(tx0.aclose(0.1), tx1.aclose(0.1))
        async with asyncio.timeout(1):
            await asyncio.gather(rx0.ended.wait(), rx1.ended.wait())
    _check(got[0], sent[0])
    _check(got[1], sent[1])
    stats = relay.stats()
    assert set(stats["pairs"]) == {str(base + 4), str(base + 6)}
    for pair in stats["pairs"].values():
        assert pair["rtp"]["forward"]["offered"] > 20 and pair["rtcp"]["backward"]["offered"] > 0
    each = [p["rtp"]["forward"]["offered"] for p in stats["pairs"].values()]
    assert stats["rtp"]["forward"]["offered"] == sum(each)


def test_port_range_arguments() -> None:
    assert parse_port_range("127.0.0.1:5000", "--listen") == ("127.0.0.1", 5000, 1)
    assert parse_port_range("127.0.0.1:40000-40009", "--to") == ("127.0.0.1", 40000, 5)
    assert parse_port_range("[::1]:40000-40001", "--to") == ("::1", 40000, 1)
    for bad in ("h:5001-5004", "h:5000-5003-1", "h:5000-5002", "h:6000-5001", "h:0-65536"):
        with pytest.raises(InputError, match="--to"):
            parse_port_range(bad, "--to")
