"""Fixtures of the robot daemon's cores: one small simulated rig shared by the tests."""

from __future__ import annotations

import pytest

from robot_client.sources import SimSource

#: Small enough to render in about a second, large enough for the spot and the wound.
SIM_SIZE = (320, 240)
LASER_EVERY = 5


@pytest.fixture(scope="session")
def sim() -> SimSource:
    """An unpaced 320x240 simulator (base views rendered once for the session)."""
    source = SimSource(
        width=SIM_SIZE[0],
        height=SIM_SIZE[1],
        fps=10.0,
        visit_seconds=3.0,
        laser_every=LASER_EVERY,
        supersample=1,
        realtime=False,
    )
    source.frame(0)
    return source
