"""Free UDP port pairs on loopback for the transport tests."""

from __future__ import annotations

import pytest

from shared.net.endpoints import free_udp_ports


def free_udp_pair(span: int = 12) -> int:
    """A port P with P .. P+span-1 free on 127.0.0.1 (RTP/RTCP pairs, relays beside)."""
    return free_udp_ports(span)


@pytest.fixture
def unused_udp_port_pair() -> int:
    return free_udp_pair()
