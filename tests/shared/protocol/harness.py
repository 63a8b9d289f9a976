"""Virtual-time runs of one session over emulated links (no sockets, reproducible)."""

from __future__ import annotations

import heapq
import itertools
from collections.abc import Callable
from typing import Any

from shared.net.netem import Link, LinkProfile
from shared.protocol.session import ReceiverConfig, ReceiverSession, SenderConfig, SenderSession
from shared.sim.stream import SyntheticStream, check

KEY = bytes(range(32))


def simulate(
    link: LinkProfile,
    seconds: float = 10.0,
    sender: SenderConfig | None = None,
    receiver: ReceiverConfig | None = None,
    stream: SyntheticStream | None = None,
    seed: int = 7,
    tamper: Callable[[bytes], bytes] | None = None,
) -> tuple[dict[str, Any], dict[str, Any], list[Any]]:
    """Run a sender and a receiver for ``seconds`` of virtual time; returns both sides'
    statistics and the receiver's frames (with fates)."""
    t0 = 1_800_000_000.0
    s_cfg = sender or SenderConfig()
    r_cfg = receiver or ReceiverConfig()
    r_cfg.keep_frames = True
    tx = SenderSession(KEY, s_cfg, t0)
    rx = ReceiverSession(KEY, r_cfg, t0)
    video = stream or SyntheticStream()
    links = {name: Link(link, seed + i) for i, name in enumerate(("rtp", "rtcp", "fb"))}
    events: list[tuple[float, int, Callable[[], None]]] = []
    order = itertools.count()

    def at(t: float, fn: Callable[[], None]) -> None:
        heapq.heappush(events, (t, next(order), fn))

    def send(name: str, data: bytes, now: float, deliver: Callable[[bytes, float], None]) -> None:
        for arrival in links[name].transit(len(data), now):
            at(arrival, lambda d=data, a=arrival: deliver(tamper(d) if tamper else d, a))

    def to_rx_rtp(data: bytes, now: float) -> None:
        rx.on_rtp(data, ("robot", 1), now)
        schedule_poll(now)

    def to_rx_rtcp(data: bytes, now: float) -> None:
        rx.on_rtcp(data, ("robot", 2), now)

    def to_tx_rtcp(data: bytes, now: float) -> None:
        for rtx in tx.on_rtcp(data, now):
            send("rtp", rtx, now, to_rx_rtp)

    polls: set[float] = set()

    def schedule_poll(now: float) -> None:
        t = rx.next_wakeup(now)
        if t not in polls:
            polls.add(t)
            at(t, lambda t=t: poll(t))

    def poll(now: float) -> None:
        polls.discard(now)
        for fb in rx.poll(now):
            send("fb", fb, now, to_tx_rtcp)
        if now < t0 + seconds + 1.5:
            schedule_poll(now)

    frame_interval = 1.0 / video.fps
    n_frames = int(seconds * video.fps)

    def frame(i: int, now: float) -> None:
        au, key = video.next(now, key=tx.key_frame_requested)
        for pkt in tx.send_frame(au, key, now):
            send("rtp", pkt, now, to_rx_rtp)
        if i + 1 < n_frames:
            at(now + frame_interval, lambda: frame(i + 1, now + frame_interval))

    def report(now: float) -> None:
        send("rtcp", tx.report(now), now, to_rx_rtcp)
        if now < t0 + seconds:
            at(
                now + (0.05 if now - t0 < 0.5 else 0.5),
                lambda: report(now + (0.05 if now - t0 < 0.5 else 0.5)),
            )

    at(t0, lambda: report(t0))
    at(t0 + 0.001, lambda: frame(0, t0 + 0.001))
    at(t0 + 0.002, lambda: schedule_poll(t0 + 0.002))
    while events:
        t, _, fn = heapq.heappop(events)
        if t > t0 + seconds + 2.0:
            break
        fn()
    end = t0 + seconds + 2.0
    stats = rx.finish(end)
    bad = sum(1 for f, fate in rx.frames if fate != "lost" and f.count and check(f.data) is None)
    stats["frames_corrupt"] = bad
    return tx.stats(), stats, rx.frames
