"""A simple loss- and delay-based sender rate controller, sans-IO (the robot's lossy layer).

The receiver's RTCP reports (RFC 3550 section 6.4.1) say how much of the last interval was
lost (``fraction lost``), and answer the sender's last SR (LSR/DLSR: the round trip); the
sender knows what it sent in that interval, so what arrived (the throughput) too. From these
:class:`RateController` keeps a target bit rate for the encoder, bounded
``[min_bps, max_bps]``, with the rules of the loss-based half of Google Congestion Control
(draft-ietf-rmcat-gcc-02 section 6; RFC 8698, NADA, for the delay idea) reduced to what
RTCP receiver reports carry:

=====================================  ===================================================
report                                 target
=====================================  ===================================================
loss > ``high_loss`` (10 %)            ``target * (1 - 0.5 * loss)`` (a decrease)
round trip > min + 50 ms              ``target * delay_decrease`` (0.85: a decrease)
round trip > min + 25 ms              held (the queue grows: no increase)
loss in [``low_loss``, ``high_loss``]  held (random loss the repair covers)
loss < ``low_loss`` (2 %)              ``target * increase_per_s ** dt`` (8 % a second)
=====================================  ===================================================

(50 and 25 ms: ``rtt_overuse_s``, ``rtt_hold_s``.) ``dt`` is the time since the previous
report (at most ``max_step_s``), so the increase does not depend on how often reports come.
A decrease starts a ``hold_s`` pause (the reports still in flight describe the same
congestion, and the encoder needs time to follow): no further decrease and no increase
before it ends. An increase never takes the target above ``throughput_headroom`` (1.5)
times the throughput the receiver saw, when it is known (GCC's bound: the sender must not
run far ahead of what the path delivers). An encoder may spend less than its target (cheap
pictures): where the caller says what it actually sends (:meth:`RateController.
note_sending`), a decrease starts from that rate when it is the lower (GCC decreases from
the rate measured, not from a target nobody uses), and an increase stops at
``sending_headroom`` (1.5) times it. The minimum round trip seen is the baseline of the
delay rules (a path without queueing); they are off until a round trip is known. The
thresholds were set on ``telemed bench adapt`` (WiMAX, 720p: 100 / 50 ms held the rate
where the link's bursts made 2 % of the frames late).

Every time is in seconds on the caller's clock; rates in bit/s; loss a fraction (0-1).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["RateConfig", "RateController"]


@dataclass(frozen=True, slots=True)
class RateConfig:
    """The controller's bounds and rules.

    Attributes
    ----------
    min_bps, max_bps : float
        Bounds of the target, bit/s (``0 < min_bps <= max_bps``).
    start_bps : float, optional
        The first target, bit/s (``max_bps`` when omitted: the encoder's own quality
        bound, not the target, sets what cheap content costs).
    high_loss, low_loss : float
        Loss fractions above which the target decreases, and below which it increases.
    increase_per_s : float
        Multiplicative increase per second of reports below ``low_loss`` (> 1).
    rtt_overuse_s, rtt_hold_s : float
        Round trip above the smallest seen by more than this: decrease (overuse), hold.
    delay_decrease : float
        Factor of a delay-based decrease (0-1).
    hold_s : float
        Seconds after a decrease during which the target neither falls nor rises again.
    throughput_headroom : float
        An increase stops at this times the receiver's throughput (when known).
    max_step_s : float
        Longest report interval an increase counts (a gap in the reports is no licence to
        jump).
    sending_headroom : float
        An increase stops at this times the rate the encoder actually sends (when noted).
    """

    min_bps: float = 150e3
    max_bps: float = 4e6
    start_bps: float | None = None
    high_loss: float = 0.10
    low_loss: float = 0.02
    increase_per_s: float = 1.08
    rtt_overuse_s: float = 0.05
    rtt_hold_s: float = 0.025
    delay_decrease: float = 0.85
    hold_s: float = 0.5
    throughput_headroom: float = 1.5
    max_step_s: float = 1.0
    sending_headroom: float = 1.5

    def __post_init__(self) -> None:
        if not 0 < self.min_bps <= self.max_bps:
            raise ValueError(f"rate bounds [{self.min_bps}, {self.max_bps}] bit/s are not valid")
        if self.start_bps is not None and not self.min_bps <= self.start_bps <= self.max_bps:
            raise ValueError(f"start rate {self.start_bps} bit/s is outside the bounds")
        if not 0 <= self.low_loss <= self.high_loss <= 1:
            raise ValueError("loss thresholds need 0 <= low_loss <= high_loss <= 1")
        if self.increase_per_s < 1 or not 0 < self.delay_decrease < 1:
            raise ValueError("increase_per_s must be >= 1 and delay_decrease in (0, 1)")
        if self.rtt_hold_s > self.rtt_overuse_s:
            raise ValueError("rtt_hold_s must not exceed rtt_overuse_s")


class RateController:
    """The target bit rate of one stream from its receiver reports (see the module
    docstring for the rules).

    Parameters
    ----------
    config : RateConfig, optional

    Attributes
    ----------
    target_bps : float
        The current target, bit/s.
    state : str
        What the last report did: ``"start"``, ``"increase"``, ``"hold"``,
        ``"decrease-loss"``, ``"decrease-delay"``, ``"paused"`` (within ``hold_s`` of a
        decrease) or ``"capped"`` (an increase stopped by the throughput).
    min_rtt_s : float or None
        The smallest round trip seen, seconds.
    reports, decreases, increases : int
        Reports taken, and those that lowered or raised the target.
    """

    def __init__(self, config: RateConfig | None = None) -> None:
        self.config = config or RateConfig()
        c = self.config
        self.target_bps = c.start_bps if c.start_bps is not None else c.max_bps
        self.state = "start"
        self.min_rtt_s: float | None = None
        self.reports = self.decreases = self.increases = 0
        self._last: float | None = None
        self._paused_until = float("-inf")
        self.sending_bps: float | None = None

    def note_sending(self, bps: float | None) -> None:
        """What the encoder actually sent of late, bit/s (None: not known); the next
        reports' decreases start from it when it is below the target, and increases stop
        at ``sending_headroom`` times it."""
        self.sending_bps = bps if bps is None or bps > 0 else None

    def update(
        self,
        fraction_lost: float,
        now: float,
        rtt_s: float | None = None,
        throughput_bps: float | None = None,
    ) -> float:
        """Take one receiver report; returns the new target, bit/s.

        Parameters
        ----------
        fraction_lost : float
            The report's loss since the previous one, a fraction (RTCP's 8-bit value / 256).
        now : float
            Arrival time of the report, seconds.
        rtt_s : float, optional
            The round trip the report gives (LSR/DLSR), seconds.
        throughput_bps : float, optional
            What the receiver got over the report's interval, bit/s.
        """
        c = self.config
        dt = 0.0 if self._last is None else min(max(0.0, now - self._last), c.max_step_s)
        self._last = now
        self.reports += 1
        loss = min(1.0, max(0.0, fraction_lost))
        queueing = 0.0
        if rtt_s is not None and rtt_s >= 0:
            self.min_rtt_s = rtt_s if self.min_rtt_s is None else min(self.min_rtt_s, rtt_s)
            queueing = rtt_s - self.min_rtt_s
        if now < self._paused_until:
            self.state = "paused"
            return self.target_bps
        before = self.target_bps
        base = self.target_bps
        if self.sending_bps is not None:
            base = min(base, self.sending_bps)
        if loss > c.high_loss:
            self._decrease(base * (1.0 - 0.5 * loss), now, "decrease-loss")
        elif queueing > c.rtt_overuse_s:
            self._decrease(base * c.delay_decrease, now, "decrease-delay")
        elif queueing > c.rtt_hold_s or loss >= c.low_loss:
            self.state = "hold"
        else:
            target = self.target_bps * c.increase_per_s**dt
            self.state = "increase"
            caps = []
            if throughput_bps is not None and throughput_bps > 0:
                caps.append(c.throughput_headroom * throughput_bps)
            if self.sending_bps is not None:
                caps.append(c.sending_headroom * self.sending_bps)
            if caps and target > min(caps):
                target = max(self.target_bps, min(caps))  # an increase never lowers
                self.state = "capped"
            self.target_bps = min(c.max_bps, target)
            if self.target_bps > before:
                self.increases += 1
        return self.target_bps

    def _decrease(self, target: float, now: float, why: str) -> None:
        self.target_bps = max(self.config.min_bps, target)
        self._paused_until = now + self.config.hold_s
        self.state = why
        self.decreases += 1

    def stats(self) -> dict[str, object]:
        """``target_bps``, ``state``, ``reports``, ``decreases``, ``increases``,
        ``min_rtt_ms``, ``sending_bps``."""
        return {
            "target_bps": round(self.target_bps),
            "state": self.state,
            "reports": self.reports,
            "decreases": self.decreases,
            "increases": self.increases,
            "min_rtt_ms": None if self.min_rtt_s is None else round(self.min_rtt_s * 1000, 1),
            "sending_bps": None if self.sending_bps is None else round(self.sending_bps),
        }
