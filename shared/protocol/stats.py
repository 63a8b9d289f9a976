"""Reception statistics for RTCP reports (RFC 3550 appendix A.3 and A.8) and NTP time.

All times are seconds on the caller's clock (``time.time()`` in the shells, so that the SR's
NTP timestamps mean wall-clock time); packets enter with their arrival time.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.protocol.rtcp import ReportBlock
from shared.protocol.rtp import seq_delta

#: Seconds from the NTP epoch (1900) to the Unix epoch (1970).
NTP_UNIX_OFFSET = 2_208_988_800


def ntp_from_unix(seconds: float) -> int:
    """A 64-bit NTP timestamp (32.32 fixed point) of a Unix time in seconds."""
    return int((seconds + NTP_UNIX_OFFSET) * (1 << 32)) & 0xFFFFFFFFFFFFFFFF


def unix_from_ntp(ntp: int) -> float:
    """The Unix time in seconds of a 64-bit NTP timestamp."""
    return ntp / (1 << 32) - NTP_UNIX_OFFSET


def ntp_middle(ntp: int) -> int:
    """The middle 32 bits of an NTP timestamp (the LSR field)."""
    return (ntp >> 16) & 0xFFFFFFFF


def round_trip_s(block: ReportBlock, now: float) -> float | None:
    """RTT in seconds from a report block answering our SR (RFC 3550 section 6.4.1).

    ``now`` is the arrival time (Unix seconds) of the report. ``None`` when the block
    answers no SR yet.
    """
    if block.lsr == 0:
        return None
    arrival = ntp_middle(ntp_from_unix(now))
    rtt = ((arrival - block.lsr - block.dlsr) & 0xFFFFFFFF) / 65536.0
    return rtt if rtt < 60.0 else None


@dataclass(slots=True)
class ReceptionStats:
    """Loss, extended sequence and interarrival jitter of one received SSRC.

    Parameters
    ----------
    clock_hz : int
        The media clock rate (90 000 for video).
    """

    clock_hz: int
    base_seq: int = -1
    max_seq: int = 0
    cycles: int = 0
    received: int = 0
    jitter: float = 0.0
    _transit: float | None = None
    _expected_prior: int = 0
    _received_prior: int = 0
    last_sr_ntp: int = 0
    last_sr_arrival: float = 0.0

    def update(self, sequence: int, rtp_timestamp: int, arrival: float) -> None:
        """Count one packet (duplicates should be removed before)."""
        if self.base_seq < 0:
            self.base_seq = self.max_seq = sequence
        else:
            delta = seq_delta(sequence, self.max_seq)
            if delta > 0:
                if sequence < self.max_seq:
                    self.cycles += 1 << 16
                self.max_seq = sequence
        self.received += 1
        transit = arrival * self.clock_hz - rtp_timestamp
        if self._transit is not None:
            d = abs(transit - self._transit)
            self.jitter += (d - self.jitter) / 16.0
        self._transit = transit

    @property
    def extended_max(self) -> int:
        return self.cycles + self.max_seq

    @property
    def expected(self) -> int:
        return 0 if self.base_seq < 0 else self.extended_max - self.base_seq + 1

    @property
    def lost(self) -> int:
        return self.expected - self.received

    def report(self, ssrc: int, now: float) -> ReportBlock:
        """A report block for ``ssrc``; resets the interval counts for the fraction lost."""
        expected = self.expected
        interval_expected = expected - self._expected_prior
        interval_received = self.received - self._received_prior
        self._expected_prior, self._received_prior = expected, self.received
        lost_interval = interval_expected - interval_received
        fraction = 0
        if interval_expected > 0 and lost_interval > 0:
            fraction = min(255, (lost_interval << 8) // interval_expected)
        dlsr = 0
        if self.last_sr_ntp:
            dlsr = int((now - self.last_sr_arrival) * 65536) & 0xFFFFFFFF
        return ReportBlock(
            ssrc=ssrc,
            fraction_lost=fraction,
            cumulative_lost=self.lost,
            highest_sequence=self.extended_max,
            jitter=int(self.jitter),
            lsr=ntp_middle(self.last_sr_ntp) if self.last_sr_ntp else 0,
            dlsr=dlsr,
        )
