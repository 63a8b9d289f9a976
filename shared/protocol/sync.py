"""Media clocks and lip-sync from RTCP sender reports (RFC 3550 section 6.4.1).

Each stream's SR pairs an NTP wall-clock time with the RTP timestamp of the same instant; with
it, any RTP timestamp of that stream maps to the wall-clock time of its capture, so frames of
the four cameras and the audio captured together play out together.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.protocol.stats import unix_from_ntp


@dataclass(slots=True)
class MediaClock:
    """The mapping RTP timestamp -> capture time of one stream, from its latest SR.

    Parameters
    ----------
    clock_hz : int
        The stream's media clock rate.
    """

    clock_hz: int
    sr_unix: float | None = None
    sr_rtp: int = 0

    def update(self, ntp: int, rtp_timestamp: int) -> None:
        """Take a sender report's timestamp pair."""
        self.sr_unix = unix_from_ntp(ntp)
        self.sr_rtp = rtp_timestamp

    def capture_time(self, rtp_timestamp: int) -> float | None:
        """Unix seconds at which ``rtp_timestamp`` was sampled (``None`` before any SR)."""
        if self.sr_unix is None:
            return None
        delta = ((rtp_timestamp - self.sr_rtp + 0x80000000) & 0xFFFFFFFF) - 0x80000000
        return self.sr_unix + delta / self.clock_hz


def playout_offsets(captures: dict[str, float]) -> dict[str, float]:
    """Per-stream delays (seconds) that align frames captured together.

    Parameters
    ----------
    captures : dict of str to float
        For each stream, the capture time its newest frame maps to *when it became ready*
        minus that ready time, i.e. ``capture - arrival`` (negative: the stream's latency).

    Returns
    -------
    dict of str to float
        How long to hold each stream's frames so that all play out at the slowest stream's
        latency.
    """
    slowest = min(captures.values())
    return {name: value - slowest for name, value in captures.items()}
