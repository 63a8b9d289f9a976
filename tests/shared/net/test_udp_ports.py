"""The test helper that finds free UDP ports stays out of the ephemeral range."""

from __future__ import annotations

import socket

from shared.net.udp import ephemeral_ports, free_udp_ports


def test_free_ports_are_below_the_ephemeral_range() -> None:
    low, high = ephemeral_ports()
    assert 1024 <= low < high <= 65535
    for _ in range(200):
        base = free_udp_ports(12)
        assert base % 2 == 0 and base + 12 <= low, (base, low)
    # what the system hands out for port 0 is in that range, so never one of ours
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", 0))
        assert low <= s.getsockname()[1] <= high
    finally:
        s.close()


def test_the_ports_found_are_free() -> None:
    base = free_udp_ports(4)
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(4)]
    try:
        for i, s in enumerate(socks):
            s.bind(("127.0.0.1", base + i))
    finally:
        for s in socks:
            s.close()


def test_ranges_picked_one_after_another_never_overlap() -> None:
    # a server's media range and the link in front of it are picked before either binds
    picks = [(free_udp_ports(40), 40) for _ in range(16)]
    for i, (a, n) in enumerate(picks):
        for b, m in picks[:i]:
            assert a + n <= b or b + m <= a, (a, b)
