"""The one error the transport's parsers raise."""

from __future__ import annotations

from shared.errors import InputError


class MalformedPacket(InputError):
    """A datagram that does not parse; ``reason`` is a short slug the sessions count.

    Parameters
    ----------
    reason : str
        Counter name, e.g. ``"rtp-version"`` or ``"rtcp-length"``.
    detail : str
        One human-readable line.
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail, reason=reason)
        self.reason = reason
