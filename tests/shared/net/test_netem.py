"""The link model: loss rates, burst lengths, rate limiting, delay, order and duplicates."""

from __future__ import annotations

import asyncio

import pytest

from shared.net.netem import PROFILES, Link, LinkProfile, Relay, bursty, profile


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
