"""Free UDP port pairs on loopback for the transport tests."""

from __future__ import annotations

import random
import socket

import pytest


def free_udp_pair(span: int = 12) -> int:
    """A port P with P .. P+span-1 free on 127.0.0.1 (RTP/RTCP pairs, relays beside)."""
    rng = random.Random()
    for _ in range(200):
        base = rng.randrange(20_000, 60_000, 2)
        socks = []
        try:
            for i in range(span):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError("no free UDP port range on loopback")


@pytest.fixture
def unused_udp_port_pair() -> int:
    return free_udp_pair()
