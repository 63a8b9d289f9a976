"""The link model: loss rates, burst lengths, rate limiting, delay, order and duplicates."""

from __future__ import annotations

import asyncio

import pytest

from shared.net.netem import PROFILES, Handovers, Link, LinkProfile, Relay, bursty, profile


def _run(link: Link, n: int = 40_000, gap: float = 0.0005) -> list[list[float]]:
    return [link.transit(1000, i * gap) for i in range(n)]


def test_random_loss_rate() -> None:
    out = _run(Link(LinkProfile(loss=0.05), seed=1))
    rate = sum(1 for a in out if not a) / len(out)
    assert 0.045 < rate < 0.055


def test_gilbert_elliott_mean_loss_and_burst_length() -> None:
    p = bursty(0.05, 4.0)
    assert p.mean_loss == pytest.approx(0.05)
    out = _run(Link(p, seed=2), gap=0.0)  # back to back: one chain step per packet
    lost = [not a for a in out]
    assert 0.04 < sum(lost) / len(lost) < 0.06
    bursts, run = [], 0
    for x in lost:
        if x:
            run += 1
        elif run:
            bursts.append(run)
            run = 0
    assert 3.4 < sum(bursts) / len(bursts) < 4.6


def test_sparse_flows_see_short_bursts_in_time() -> None:
    """Packets 50 ms apart (RTCP) see nearly independent loss, not 4 in a row."""
    out = _run(Link(bursty(0.05, 4.0), seed=3), n=20_000, gap=0.05)
    lost = [not a for a in out]
    pairs = sum(1 for a, b in zip(lost, lost[1:], strict=False) if a and b)
    assert pairs / max(1, sum(lost)) < 0.1


def test_rate_delay_order_and_queue() -> None:
    link = Link(LinkProfile(rate_bps=8e6, delay=0.02, jitter=0.005, queue=0.05), seed=4)
    arrivals = [link.transit(1000, 0.0) for _ in range(100)]  # a burst of 100 kB at t=0
    times = [a[0] for a in arrivals if a]
    assert times == sorted(times)  # jitter without reordering
    assert times[0] >= 0.02 + 0.001  # delay + one packet's serialisation (1 ms at 8 Mbit/s)
    assert 49 <= link.queue_drops <= 50  # 50 ms of queue at 1 ms per packet
    dup = Link(LinkProfile(duplicate=0.1), seed=5)
    copies = [len(dup.transit(100, i * 0.001)) for i in range(5000)]
    assert 400 < copies.count(2) < 600


def test_named_profiles() -> None:
    assert {"wifi", "wimax", "epon"} <= set(PROFILES)
    assert profile("random-0.1").loss == 0.1
    assert profile("bursty-0.05-3").mean_loss == pytest.approx(0.05)
    with pytest.raises(ValueError, match="unknown link profile"):
        profile("carrier-pigeon")


async def test_relay_forwards_both_directions_on_both_ports(unused_udp_port_pair: int) -> None:
    loop = asyncio.get_running_loop()
    target = unused_udp_port_pair
    listen = target + 10
    got: dict[str, list[bytes]] = {"server": [], "client": []}

    class Echo(asyncio.DatagramProtocol):
        def connection_made(self, t: asyncio.BaseTransport) -> None:
            self.t = t

        def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
            got["server"].append(data)
            self.t.sendto(b"re:" + data, addr)  # type: ignore[attr-defined]

    class Client(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
            got["client"].append(data)

    servers = [
        (await loop.create_datagram_endpoint(Echo, local_addr=("127.0.0.1", target + i)))[0]
        for i in range(2)
    ]
    async with Relay(("127.0.0.1", listen), ("127.0.0.1", target), LinkProfile(delay=0.01)) as r:
        client, _ = await loop.create_datagram_endpoint(Client, local_addr=("127.0.0.1", 0))
        client.sendto(b"rtp", ("127.0.0.1", listen))
        client.sendto(b"rtcp", ("127.0.0.1", listen + 1))
        await asyncio.sleep(0.1)
        client.close()
        stats = r.stats()
    for s in servers:
        s.close()
    assert sorted(got["server"]) == [b"rtcp", b"rtp"]
    assert sorted(got["client"]) == [b"re:rtcp", b"re:rtp"]
    assert stats["rtp"]["forward"]["offered"] == stats["rtp"]["backward"]["offered"] == 1


async def test_relay_keeps_a_burst_in_order(unused_udp_port_pair: int) -> None:
    """A frame's packets sent back to back arrive in order (no accidental reordering from
    timers with equal deadlines)."""
    loop = asyncio.get_running_loop()
    target = unused_udp_port_pair
    got: list[int] = []

    class Sink(asyncio.DatagramProtocol):
        def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
            got.append(int(data))

    sink, _ = await loop.create_datagram_endpoint(Sink, local_addr=("127.0.0.1", target))
    async with Relay(("127.0.0.1", target + 4), ("127.0.0.1", target), LinkProfile(delay=0.01)):
        client, _ = await loop.create_datagram_endpoint(
            asyncio.DatagramProtocol, local_addr=("127.0.0.1", 0)
        )
        for i in range(200):
            client.sendto(b"%d" % i, ("127.0.0.1", target + 4))
        await asyncio.sleep(0.2)
        client.close()
    sink.close()
    assert got == list(range(200))


# --- the LTE profile: handover gaps (virtual time) ----------------------------------------


def _silences(arrivals: list[float], longer_than: float) -> list[tuple[float, float]]:
    """Spans between consecutive arrivals longer than ``longer_than`` seconds."""
    times = sorted(arrivals)
    return [(a, b) for a, b in zip(times, times[1:], strict=False) if b - a > longer_than]


def test_lte_handover_gaps_and_loss_outside_them() -> None:
    p = profile("lte")
    assert (p.rate_bps, p.delay, p.handover_every, p.handover_gap) == (8e6, 0.03, 20.0, 2.5)
    link = Link(p, seed=11)
    step, n = 0.004, 150_000  # 2 Mbit/s of 1000-byte packets for 600 s: under the rate
    out = [link.transit(1000, i * step) for i in range(n)]
    arrivals = [t for a in out for t in a]
    gaps = _silences(arrivals, 0.5)  # nothing at all passes during a gap
    assert link.handovers is not None
    assert len(gaps) == link.handovers.begun - (1 if link.handovers.blocked(n * step) else 0)
    assert 600 / (1.5 * 20 + 3.75) <= len(gaps) <= 600 / (0.5 * 20 + 1.25)  # one every 10-30 s
    lengths = [b - a for a, b in gaps]
    assert all(1.25 - 0.05 <= x <= 3.75 + 0.05 for x in lengths), lengths
    assert abs(sum(lengths) / len(lengths) - 2.5) < 0.4
    assert all(b - a >= 10.0 - 0.1 for (_, a), (b, _) in zip(gaps, gaps[1:], strict=False))
    dropped = link.gap_drops / link.offered  # the share of time in gaps, 2.5 / 22.5 on average
    assert abs(dropped - sum(lengths) / 600) < 0.01 and 0.06 < dropped < 0.17
    outside = link.lost / (link.offered - link.gap_drops)  # the fades' loss between gaps
    assert abs(outside - p.mean_loss) < 0.003 and p.mean_loss == pytest.approx(0.01)


def test_lte_rate_between_gaps() -> None:
    link = Link(profile("lte"), seed=12)
    step, n, size = 0.0005, 240_000, 1000  # 16 Mbit/s offered for 120 s: twice the rate
    got = [(i * step, link.transit(size, i * step)) for i in range(n)]
    assert link.queue_drops > n // 3  # the bottleneck sheds what does not fit
    assert link.handovers is not None and link.handovers.begun >= 3
    delivered = sum(len(a) for _, a in got) * size * 8
    open_s = 120 * (1 - link.gap_drops / link.offered)  # time the radio was up
    rate = delivered / open_s
    assert 0.95 * 8e6 * (1 - 0.01) < rate < 1.03 * 8e6, rate


def test_one_radio_one_gap_schedule() -> None:
    """Both directions of every port of a relay fall silent at the same moments."""
    p = profile("lte")
    shared = Handovers(p.handover_every, p.handover_gap, seed=3)
    links = [Link(p, seed=k, handovers=shared) for k in range(4)]
    for i in range(100_000):  # 200 s
        t = i * 0.002
        results = [lk.transit(200, t) for lk in links]
        if shared.blocked(t):
            assert not any(results)
    drops = {lk.gap_drops for lk in links}
    assert len(drops) == 1 and drops.pop() > 0  # the same datagrams' moments, all four links
    assert Relay(("127.0.0.1", 1), ("127.0.0.1", 3), p, pairs=2).handovers is not None
    assert Relay(("127.0.0.1", 1), ("127.0.0.1", 3), profile("wifi")).handovers is None
    with pytest.raises(ValueError):
        Handovers(0.0, 1.0)
