"""Free UDP port ranges on loopback for the transport tests."""

from __future__ import annotations

import pytest

from shared.net.endpoints import free_udp_ports


@pytest.fixture
def unused_udp_port_pair() -> int:
    return free_udp_ports(12)
