"""Positioning: the controller on distance + interval, the simulated rig, the laser interlock."""

from __future__ import annotations

import asyncio
import logging
from collections.abc import Iterator, Sequence
from typing import Any

import pytest

from robot_client.pipeline import measure_distance
from robot_client.positioning import (
    Controller,
    LaserInterlock,
    LoggingMotion,
    Measured,
    PositioningConfig,
    SimMotion,
    decide,
    positioner_for,
)
from robot_client.sources import Picture, SimSource
from shared.errors import InputError
from tests.robot_client.conftest import SIM_SIZE

CFG = PositioningConfig()  # 600 mm +- 10, intervals up to 60 mm trusted


@pytest.fixture(scope="module")
def rig() -> Iterator[SimSource]:
    """A 320x240 simulator of its own (its rig moves): back at the start for each use."""
    src = SimSource(width=SIM_SIZE[0], height=SIM_SIZE[1], fps=10.0, visit_seconds=4.0,
                    laser_every=2, realtime=False)  # fmt: skip
    src.preview()
    yield src


@pytest.fixture
def sim(rig: SimSource) -> SimSource:
    rig.move_rig(-rig.offset_mm)
    rig.laser_gate = None
    return rig


def _measure(src: SimSource) -> Any:
    def measure(pictures: Sequence[Picture]) -> dict[str, Any] | None:
        return measure_distance(pictures, src.rig)

    return measure


# --- the pure rule ------------------------------------------------------------------------


def test_decide() -> None:
    assert decide(CFG, None).status == "no-target"
    assert decide(CFG, Measured(1700.0, 1650.0, 1750.0)).status == "out-of-range"
    wide = decide(CFG, Measured(900.0, 850.0, 950.0))
    assert (wide.status, wide.move_mm, wide.width_mm) == ("untrusted", 0.0, 100.0)
    assert decide(CFG, Measured(603.0, 599.0, 607.0)).status == "in-position"
    # inside the band by its estimate, but the interval is wider than the band: cannot tell
    assert decide(CFG, Measured(602.0, 589.0, 615.0)).status == "untrusted"
    far = decide(CFG, Measured(900.0, 890.0, 910.0))
    assert far.status == "move" and far.move_mm == -200.0  # clipped: at most 200 mm a step
    near = decide(CFG, Measured(450.0, 449.0, 451.0))
    assert near.status == "move" and near.move_mm == pytest.approx(120.0)  # 0.8 x 150, away
    edge = decide(CFG, Measured(607.0, 603.0, 611.0))  # sticks out of the band by 1 mm
    assert edge.status == "move" and edge.move_mm == pytest.approx(-5.6)
    with pytest.raises(ValueError):
        PositioningConfig(target_mm=2000.0)


def test_hold_waits_for_patience() -> None:
    c = Controller(CFG)
    out = Measured(640.0, 636.0, 644.0)
    assert [c.hold(out).status for _ in range(3)] == ["wait", "wait", "move"]
    assert c.hold(Measured(600.0, 596.0, 604.0)).status == "in-position"
    assert [c.hold(out).status for _ in range(2)] == ["wait", "wait"]  # counted afresh


# --- on the simulated rig -----------------------------------------------------------------


@pytest.mark.parametrize("start_mm", [900.0, 450.0])
def test_converges_on_the_simulated_rig(sim: SimSource, start_mm: float) -> None:
    sim.move_rig(start_mm - sim.truth_distance())
    assert sim.truth_distance() == pytest.approx(start_mm, abs=1.0)
    p = positioner_for(sim, CFG, _measure(sim))
    assert isinstance(p.motion, SimMotion)
    report = asyncio.run(p.run_phase())
    assert report.outcome == "converged", report.summary()
    assert report.steps <= 10 and 1 <= report.moves <= 6
    assert abs(sim.truth_distance() - CFG.target_mm) <= CFG.tolerance_mm
    lo, hi = report.interval_mm or (0.0, 0.0)
    assert CFG.target_mm - CFG.tolerance_mm <= lo <= hi <= CFG.target_mm + CFG.tolerance_mm
    assert report.moved_mm == pytest.approx(p.motion.moved_mm)


def test_refuses_to_move_on_a_too_wide_interval(
    sim: SimSource, caplog: pytest.LogCaptureFixture
) -> None:
    sim.move_rig(150.0)  # 750 mm: its interval is ~13 mm wide, more than this config trusts
    strict = PositioningConfig(max_interval_mm=5.0, give_up=4)
    p = positioner_for(sim, strict, _measure(sim))
    with caplog.at_level(logging.WARNING, logger="robot_client.positioning"):
        report = asyncio.run(p.run_phase())
    assert report.outcome == "untrusted" and report.moves == 0 and report.untrusted == 4
    assert sim.offset_mm == 150.0  # never moved
    assert "too wide to trust" in caplog.text
    assert sum("too wide" in r.message for r in caplog.records) == 1  # once, not per frame


def test_no_target_in_range_is_reported_and_not_chased(sim: SimSource) -> None:
    sim.move_rig(1100.0)  # 1700 mm: beyond the working range
    p = positioner_for(sim, PositioningConfig(give_up=3, probe_every=2), _measure(sim))
    report = asyncio.run(p.run_phase())
    assert report.outcome == "no-target" and report.moves == 0
    assert not p.interlock.armed


def test_the_phase_is_skipped_without_preview() -> None:
    class Files:
        rig: dict[str, Any] = {}

    p = positioner_for(Files(), CFG, lambda pictures: None)
    assert isinstance(p.motion, LoggingMotion) and not p.gated
    assert asyncio.run(p.run_phase()).outcome == "skipped"


# --- the laser interlock -------------------------------------------------------------------


def test_interlock_rule() -> None:
    lock = LaserInterlock((300.0, 1500.0), probe_every=3)
    assert lock.fire()  # tripped at the start: the first slot probes
    lock.observe(None)
    assert [lock.fire() for _ in range(6)] == [False, False, True, False, False, True]
    assert lock.observe(Measured(600.0, 595.0, 605.0))
    assert all(lock.fire() for _ in range(5))  # armed: every slot fires
    assert not lock.observe(Measured(1600.0, 1550.0, 1650.0))  # out of the working range
    assert [lock.fire() for _ in range(3)] == [False, False, True]
    assert lock.probes == 4 and lock.fired == 9


def test_laser_only_in_measurement_frames_and_off_without_a_target(sim: SimSource) -> None:
    p = positioner_for(sim, PositioningConfig(probe_every=3), _measure(sim))
    assert p.gated and sim.laser_gate is not None

    def visit(frames: range) -> list[int]:
        lit = []
        for index in frames:
            pictures = sim.frame(index)
            assert all(q.laser_on == pictures[0].laser_on for q in pictures)
            if pictures[0].laser_on:
                assert index % sim.laser_every == sim.laser_every - 1  # a measurement slot
                lit.append(index)
                asyncio.run(p.observe(measure_distance(pictures, sim.rig)))
        return lit

    assert visit(range(0, 12)) == [1, 3, 5, 7, 9, 11]  # a target at 600 mm: every slot
    assert p.interlock.armed
    sim.move_rig(1100.0)  # the patient is now out of the working range
    lit = visit(range(12, 36))
    assert lit[0] == 13 and not p.interlock.armed  # one slot finds nothing and trips it
    assert lit[1:] == [19, 25, 31]  # then a probe every third slot only
    sim.move_rig(-1100.0)
    lit = visit(range(36, 48))
    assert lit == [37, 39, 41, 43, 45, 47]  # the probe at 37 re-arms it


def test_hold_moves_the_rig_during_the_visit(sim: SimSource) -> None:
    p = positioner_for(sim, CFG, _measure(sim))
    sim.move_rig(40.0)  # the patient shifted away mid-visit: 640 mm
    statuses = []
    for index in range(1, 14, 2):  # laser slots only
        pictures = sim.frame(index)
        statuses.append(asyncio.run(p.observe(measure_distance(pictures, sim.rig))).status)
    assert statuses[:3] == ["wait", "wait", "move"]
    assert "in-position" in statuses[3:]
    assert abs(sim.truth_distance() - CFG.target_mm) <= CFG.tolerance_mm


def test_logging_motion_logs_sparingly(caplog: pytest.LogCaptureFixture) -> None:
    t = [0.0]
    motion = LoggingMotion(every_s=5.0, clock=lambda: t[0])
    with caplog.at_level(logging.INFO, logger="robot_client.positioning"):
        for i in range(10):
            t[0] = i * 1.0
            asyncio.run(motion.move(-12.5))
    assert motion.commands == [-12.5] * 10
    lines = [r.getMessage() for r in caplog.records]
    assert len(lines) == 2 and "+4 more" in lines[1]


def test_a_file_source_measured_every_frame_logs_little(caplog: pytest.LogCaptureFixture) -> None:
    class Files:  # a recording at 700 mm: no preview, no laser to switch, no base to move
        rig: dict[str, Any] = {}

    p = positioner_for(Files(), CFG, lambda pictures: None)
    result = {"distance_mm": 700.0, "interval_mm": [696.0, 704.0]}
    with caplog.at_level(logging.INFO, logger="robot_client.positioning"):
        decisions = [asyncio.run(p.observe(result)).status for _ in range(90)]
    assert decisions.count("move") == 30
    assert isinstance(p.motion, LoggingMotion) and len(p.motion.commands) == 30
    assert len(caplog.records) <= 4  # armed once, the hold's move once, the commands rarely


def test_rig_refuses_to_run_into_the_patient(sim: SimSource) -> None:
    with pytest.raises(InputError):
        sim.move_rig(-700.0)
