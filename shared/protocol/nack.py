"""The receiver's NACK scheduler (RFC 4585 generic NACK), FEC first.

A sequence number becomes *missing* when a later packet shows it should exist (a gap, a
fragment's frame range, an FEC block's range). It is NACKed only after ``hold`` seconds, the
time the block's parity packets need to arrive, and only if FEC cannot rebuild it: for a
block whose shape is known, just as many of its missing packets as the code still lacks.
Every NACK is sent twice, ``repeat_gap`` apart (feedback crosses the same lossy link);
unanswered NACKs are repeated every ``max(retry_factor * rtt, min_retry)`` until the
packet's deadline, at most ``max_tries`` times.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass


@dataclass(slots=True)
class Missing:
    detected: float
    due: float
    deadline: float
    tries: int = 0
    last_nack: float = 0.0
    repeat_at: float = float("inf")


class NackScheduler:
    """Missing packets and when to ask for them.

    Parameters
    ----------
    hold : float
        Seconds to wait for reordering and FEC before the first NACK.
    rtt : float
        Initial round-trip estimate in seconds (refined by :meth:`answered`).
    """

    def __init__(
        self,
        hold: float = 0.012,
        rtt: float = 0.05,
        retry_factor: float = 1.2,
        min_retry: float = 0.01,
        max_tries: int = 10,
        repeat_gap: float = 0.005,
    ) -> None:
        self.hold = hold
        self.rtt = rtt
        self.retry_factor = retry_factor
        self.min_retry = min_retry
        self.max_tries = max_tries
        self.repeat_gap = repeat_gap
        self.missing: dict[int, Missing] = {}
        self.nacks_sent = 0
        self.given_up = 0

    def add(self, ext_seq: int, now: float, deadline: float) -> None:
        """Note a missing packet (no-op if already noted)."""
        if ext_seq not in self.missing:
            self.missing[ext_seq] = Missing(now, now + self.hold, deadline)

    def arrived(self, ext_seq: int, now: float, retransmission: bool) -> None:
        """A packet arrived (original, RTX or rebuilt by FEC); RTX answers refine the RTT."""
        entry = self.missing.pop(ext_seq, None)
        if entry is not None and retransmission and entry.tries == 1:
            sample = now - entry.last_nack
            self.rtt += (sample - self.rtt) / 4.0

    def due(self, now: float, needed: Callable[[list[int]], list[int]]) -> list[int]:
        """Sequence numbers to NACK now.

        Parameters
        ----------
        now : float
        needed : callable
            Given the due missing numbers, returns the subset FEC cannot rebuild (the
            session knows the blocks).
        """
        expired = [
            s for s, m in self.missing.items() if now > m.deadline or m.tries >= self.max_tries
        ]
        for s in expired:
            del self.missing[s]
        self.given_up += len(expired)
        ready = sorted(s for s, m in self.missing.items() if m.due <= now)
        ask = needed(ready) if ready else []
        interval = max(self.retry_factor * self.rtt, self.min_retry)
        asked = set(ask)
        for s in ready:
            m = self.missing[s]
            if s in asked:
                m.tries += 1
                m.last_nack = now
                m.repeat_at = now + self.repeat_gap
            m.due = now + interval
        self.nacks_sent += len(ask)
        # Each request goes out a second time a few ms later: feedback crosses the same
        # lossy link, and a lost NACK would cost a whole retry interval.
        repeats = [s for s, m in self.missing.items() if m.repeat_at <= now and s not in asked]
        for s in repeats:
            self.missing[s].repeat_at = float("inf")
        return sorted(ask + repeats)

    def next_due(self) -> float | None:
        """The earliest time :meth:`due` may return something."""
        return min((min(m.due, m.repeat_at) for m in self.missing.values()), default=None)
