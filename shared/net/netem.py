"""A network emulator for RTP sessions: link models and a UDP relay that applies them.

:class:`Link` is the pure model: for each datagram offered at time ``t`` it answers when
copies arrive (none when lost, two when duplicated). It has a bottleneck rate with a
drop-tail queue, a one-way delay, jitter (order-preserving, like a real path: packets do not
overtake unless *reordered*), random loss, Gilbert-Elliott burst loss, reordering and
duplication. :class:`Relay` puts one link in each direction between a session's two port
pairs (RTP on PORT, RTCP on PORT+1), so feedback crosses a lossy path too; with ``pairs``
it relays a whole range of session ports (the file server's), every port its own links, in
one event loop.

Named profiles model the seed's links (the figures are typical published ones, not
measurements of a particular hospital):

=========  ==========  ========  =======  ==============================================
profile    rate        one-way   jitter   loss
=========  ==========  ========  =======  ==============================================
``wifi``   30 Mbit/s   3 ms      2 ms     802.11 ward: 1.5 % in bursts of ~3 (GE)
``wimax``  12 Mbit/s   25 ms     8 ms     802.16e uplink: 3 % in bursts of ~4, 0.5 % reorder
``epon``   1 Gbit/s    0.5 ms    0.1 ms   EPON backbone: 0.01 % random
``lte``    8 Mbit/s    30 ms     8 ms     ambulance uplink: 1 % in fades of ~8 packets, and
                                          handover gaps (below)
=========  ==========  ========  =======  ==============================================

**Handover gaps** (``lte``): a moving robot (the seed's ambulances) changes cells, and at
the edges of coverage the radio link drops and is re-established; meanwhile no packet
passes, either way, on any port. :class:`Handovers` draws the gaps on the relay's clock:
the first after an interval from the first packet, then one every ``handover_every``
seconds on average (each interval uniform in 0.5-1.5 times it), each lasting
``handover_gap`` on average (uniform in 0.5-1.5 times: 1.25-3.75 s for ``lte``'s 2.5 s,
one every 10-30 s). Every link of one :class:`Relay` shares one schedule (one radio); a
datagram offered during a gap is dropped (``gap_drops``).
"""

from __future__ import annotations

import asyncio
import functools
import random
from dataclasses import dataclass
from typing import Any, cast

from shared.net.udp import Address, widen_buffers


@dataclass(frozen=True, slots=True)
class LinkProfile:
    """Impairments of one direction of a link.

    Attributes
    ----------
    name : str
    rate_bps : float
        Bottleneck rate, bit/s (0: unlimited).
    delay : float
        One-way propagation delay, seconds.
    jitter : float
        Standard deviation of extra queueing delay, seconds.
    loss : float
        Independent loss probability.
    p_good_bad, p_bad_good : float
        Gilbert-Elliott transition probabilities per packet (0: no burst model).
    loss_bad : float
        Loss probability in the bad state (1: every packet of a burst is lost).
    reorder : float
        Probability that a packet skips the jitter ordering (may overtake).
    duplicate : float
        Probability that a packet arrives twice.
    queue : float
        Drop-tail queue size, in seconds of the bottleneck rate.
    slot : float
        The Gilbert-Elliott chain advances one step per packet *and* one per ``slot``
        seconds of idle time, so a burst is a few packets of a dense flow but a short span
        of time for a sparse one (RTCP feedback is not lost for seconds at a time).
    handover_every : float
        Mean seconds between handover gaps (0: none; see :class:`Handovers`).
    handover_gap : float
        Mean length of a handover gap, seconds.
    """

    name: str = "custom"
    rate_bps: float = 0.0
    delay: float = 0.0
    jitter: float = 0.0
    loss: float = 0.0
    p_good_bad: float = 0.0
    p_bad_good: float = 0.0
    loss_bad: float = 1.0
    reorder: float = 0.0
    duplicate: float = 0.0
    queue: float = 0.25
    slot: float = 0.001
    handover_every: float = 0.0
    handover_gap: float = 0.0

    @property
    def mean_loss(self) -> float:
        """Long-run loss probability of the model outside handover gaps."""
        burst = 0.0
        if self.p_good_bad > 0:
            burst = self.p_good_bad / (self.p_good_bad + self.p_bad_good) * self.loss_bad
        return 1 - (1 - self.loss) * (1 - burst)


def bursty(mean_loss: float, mean_burst: float, **kw: Any) -> LinkProfile:
    """A Gilbert-Elliott profile with the given long-run loss and mean burst length
    (packets), every packet of a burst lost."""
    p_bg = 1.0 / mean_burst
    p_gb = mean_loss * p_bg / (1.0 - mean_loss)
    kw.setdefault("name", f"bursty-{mean_loss:g}-{mean_burst:g}")
    return LinkProfile(p_good_bad=p_gb, p_bad_good=p_bg, **kw)


PROFILES: dict[str, LinkProfile] = {
    "none": LinkProfile(name="none"),
    "wifi": bursty(0.015, 3.0, name="wifi", rate_bps=30e6, delay=0.003, jitter=0.002),
    "wimax": bursty(
        0.03, 4.0, name="wimax", rate_bps=12e6, delay=0.025, jitter=0.008, reorder=0.005
    ),
    "epon": LinkProfile(name="epon", rate_bps=1e9, delay=0.0005, jitter=0.0001, loss=0.0001),
    "lte": bursty(
        0.01,
        8.0,
        name="lte",
        rate_bps=8e6,
        delay=0.030,
        jitter=0.008,
        handover_every=20.0,
        handover_gap=2.5,
    ),
}


def profile(name: str) -> LinkProfile:
    """A named profile; ``random-P`` and ``bursty-P-B`` build loss models on the fly."""
    if name in PROFILES:
        return PROFILES[name]
    parts = name.split("-")
    try:
        if parts[0] == "random" and len(parts) == 2:
            return LinkProfile(name=name, loss=float(parts[1]))
        if parts[0] == "bursty" and len(parts) == 3:
            return bursty(float(parts[1]), float(parts[2]), name=name)
    except ValueError:
        pass
    raise ValueError(
        f"unknown link profile {name!r}: one of {', '.join(PROFILES)}, random-P, bursty-P-BURST"
    )


class Handovers:
    """The handover gaps of one radio link, drawn on the caller's clock (see the module
    docstring); shared by every :class:`Link` of a relay.

    Parameters
    ----------
    every : float
        Mean seconds between gaps (> 0).
    gap : float
        Mean gap length, seconds (> 0).
    seed : int, optional

    Attributes
    ----------
    begun : int
        Gaps that began by the latest time asked about.
    """

    def __init__(self, every: float, gap: float, seed: int | None = None) -> None:
        if not (every > 0 and gap > 0):
            raise ValueError("handover gaps need every > 0 and gap > 0")
        self.every, self.gap = every, gap
        self.rng = random.Random(seed)  # noqa: S311 (a simulation, not a secret)
        self.start: float | None = None
        self.end = 0.0
        self.begun = 0
        self._counted = False

    def _next(self, after: float) -> None:
        self.start = after + self.every * self.rng.uniform(0.5, 1.5)
        self.end = self.start + self.gap * self.rng.uniform(0.5, 1.5)
        self._counted = False

    def blocked(self, now: float) -> bool:
        """Whether ``now`` falls in a gap (times must not go back)."""
        if self.start is None:
            self._next(now)
        while now >= self.end:
            if not self._counted:
                self.begun += 1
            self._next(self.end)
        assert self.start is not None
        if now >= self.start:
            if not self._counted:
                self.begun += 1
                self._counted = True
            return True
        return False


class Link:
    """The pure model of one direction.

    Parameters
    ----------
    profile : LinkProfile
    seed : int, optional
        Random seed (reproducible runs).
    handovers : Handovers, optional
        The gap schedule this link shares with others (one radio); by default its own
        when the profile has handover gaps.
    """

    def __init__(
        self, profile: LinkProfile, seed: int | None = None, handovers: Handovers | None = None
    ) -> None:
        self.profile = profile
        self.rng = random.Random(seed)  # noqa: S311 (a simulation, not a secret)
        self.bad = False
        self._last_step = 0.0
        self._free = 0.0  # when the bottleneck finishes its queue
        self._last_arrival = 0.0
        self.offered = self.lost = self.duplicated = self.queue_drops = self.gap_drops = 0
        if handovers is None and profile.handover_every > 0 and profile.handover_gap > 0:
            handovers = Handovers(
                profile.handover_every, profile.handover_gap, None if seed is None else ~seed
            )
        self.handovers = handovers

    def transit(self, size: int, now: float) -> list[float]:
        """Arrival times of a ``size``-byte datagram sent at ``now`` (empty: lost)."""
        p, rng = self.profile, self.rng
        self.offered += 1
        if self.handovers is not None and self.handovers.blocked(now):
            self.gap_drops += 1
            return []
        if p.p_good_bad > 0:
            steps = 1
            if p.slot > 0 and self._last_step:
                steps = max(1, int((now - self._last_step) / p.slot))
            self._last_step = now
            # n steps of the two-state chain in closed form: P(bad) = pi + (s - pi) * lam^n
            pi = p.p_good_bad / (p.p_good_bad + p.p_bad_good)
            lam = 1.0 - p.p_good_bad - p.p_bad_good
            p_bad = pi + ((1.0 if self.bad else 0.0) - pi) * lam**steps
            self.bad = rng.random() < p_bad
        lost = rng.random() < p.loss or (self.bad and rng.random() < p.loss_bad)
        start = max(now, self._free)
        if p.rate_bps > 0:
            if start - now > p.queue:
                self.queue_drops += 1
                return []
            self._free = start + size * 8 / p.rate_bps
            start = self._free
        if lost:
            self.lost += 1
            return []
        arrival = start + p.delay + (abs(rng.gauss(0.0, p.jitter)) if p.jitter else 0.0)
        if rng.random() >= p.reorder:
            # jitter does not reorder; strictly increasing times keep the relay's timers
            # (asyncio orders equal deadlines arbitrarily) first in, first out
            arrival = max(arrival, self._last_arrival + 1e-6)
            self._last_arrival = arrival
        times = [arrival]
        if p.duplicate and rng.random() < p.duplicate:
            self.duplicated += 1
            times.append(arrival + 0.0005)
        return times

    def stats(self) -> dict[str, int]:
        return {
            "offered": self.offered,
            "lost": self.lost,
            "queue_drops": self.queue_drops,
            "gap_drops": self.gap_drops,
            "duplicated": self.duplicated,
        }


class _Port(asyncio.DatagramProtocol):
    """One relayed port: datagrams from the client go to the target and back."""

    def __init__(self, target: Address, forward: Link, backward: Link) -> None:
        self.target = target
        self.forward, self.backward = forward, backward
        self.client: Address | None = None
        self.transport: asyncio.DatagramTransport | None = None
        self.loop = asyncio.get_running_loop()

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = cast(asyncio.DatagramTransport, transport)

    def datagram_received(self, data: bytes, addr: Address) -> None:
        now = self.loop.time()
        if addr == self.target:
            if self.client is None:
                return  # nobody to answer to yet
            dest, link = self.client, self.backward
        else:
            self.client = addr  # the sending side; it may move (a new access point)
            dest, link = self.target, self.forward
        for at in link.transit(len(data), now):
            self.loop.call_at(at, self._deliver, data, dest)

    def _deliver(self, data: bytes, dest: Address) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.transport.sendto(data, dest)


class Relay:
    """Relays ``pairs`` session port pairs: ``listen + 2j`` / ``listen + 2j + 1`` to
    ``target + 2j`` / ``target + 2j + 1`` (RTP / RTCP), each direction of each port through
    its own emulated link (all of ``forward`` one way, ``backward`` the other).

    Use ``async with Relay(...)``; :meth:`stats` gives the per-link counts.

    Parameters
    ----------
    listen : (str, int)
        Where the senders send: the first RTP port of the range.
    target : (str, int)
        The receivers: the first RTP port of theirs.
    forward : LinkProfile
        Sender -> receiver.
    backward : LinkProfile, optional
        Receiver -> sender (``forward`` by default).
    seed : int, optional
        Random seed (reproducible runs; each link derives its own).
    pairs : int
        Port pairs relayed (1: one session, ``listen`` and ``listen + 1``).
    """

    def __init__(
        self,
        listen: Address,
        target: Address,
        forward: LinkProfile,
        backward: LinkProfile | None = None,
        seed: int | None = None,
        pairs: int = 1,
    ) -> None:
        if pairs < 1:
            raise ValueError(f"pairs must be >= 1, got {pairs}")
        self.listen, self.target = listen, target
        self.forward_profile = forward
        self.backward_profile = backward or forward
        self.seed = seed
        self.pairs = pairs
        self.ports: list[_Port] = []
        self._transports: list[asyncio.DatagramTransport] = []
        #: One gap schedule for every port and both directions (one radio), if any.
        self.handovers: Handovers | None = None
        with_gaps = [p for p in (forward, self.backward_profile) if p.handover_every > 0]
        if with_gaps and with_gaps[0].handover_gap > 0:
            first = with_gaps[0]
            self.handovers = Handovers(first.handover_every, first.handover_gap,
                                       None if seed is None else ~seed)  # fmt: skip

    async def __aenter__(self) -> Relay:
        loop = asyncio.get_running_loop()
        try:
            for i in range(2 * self.pairs):
                seed = None if self.seed is None else self.seed * 4 * self.pairs + 2 * i
                fwd = Link(self.forward_profile, seed, self.handovers)
                bwd = Link(self.backward_profile, None if seed is None else seed + 1,
                           self.handovers)  # fmt: skip
                target = (self.target[0], self.target[1] + i)
                port = _Port(target, fwd, bwd)
                transport, _ = await loop.create_datagram_endpoint(
                    functools.partial(lambda p: p, port),
                    local_addr=(self.listen[0], self.listen[1] + i),
                )
                widen_buffers(transport)
                self.ports.append(port)
                self._transports.append(transport)
        except BaseException:
            await self.__aexit__()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        for t in self._transports:
            t.close()

    def pair_stats(self, j: int) -> dict[str, Any]:
        """Counts of pair ``j``: ``{"rtp"|"rtcp": {"forward"|"backward": counts}}``."""
        return {
            name: {"forward": p.forward.stats(), "backward": p.backward.stats()}
            for name, p in zip(("rtp", "rtcp"), self.ports[2 * j : 2 * j + 2], strict=True)
        }

    def stats(self) -> dict[str, Any]:
        """Per-link counts. One pair: ``{"rtp": ..., "rtcp": ...}``; a range: the same
        summed over its pairs, plus ``"pairs"``: each pair's counts by its listen RTP
        port. With handover gaps, ``"handovers"``: the gaps begun."""
        if self.pairs == 1:
            one = self.pair_stats(0)
            if self.handovers is not None:
                one["handovers"] = self.handovers.begun
            return one
        each = {str(self.listen[1] + 2 * j): self.pair_stats(j) for j in range(self.pairs)}
        total: dict[str, Any] = {}
        for name in ("rtp", "rtcp"):
            total[name] = {}
            for way in ("forward", "backward"):
                summed: dict[str, int] = {}
                for counts in each.values():
                    for key, value in counts[name][way].items():
                        summed[key] = summed.get(key, 0) + value
                total[name][way] = summed
        total["pairs"] = each
        if self.handovers is not None:
            total["handovers"] = self.handovers.begun
        return total
