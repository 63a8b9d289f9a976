"""The errors the transport's and the sensors' parsers raise."""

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


class MalformedCharacteristic(InputError):
    """A Bluetooth GATT characteristic value that does not parse (:mod:`shared.protocol.gatt`).

    Parameters
    ----------
    reason : str
        Short slug, e.g. ``"hr-truncated"`` or ``"date-time"``.
    detail : str
        One human-readable line (never the value's bytes: they are a patient's vitals).
    """

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(detail, reason=reason)
        self.reason = reason
