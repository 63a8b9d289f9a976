"""Positioning: the robot "positions itself on a fixed distance from the center of the ROI".

A pure controller on the laser distance and its tolerance interval
(:func:`robot_client.pipeline.measure_distance`) commands the base through a :class:`Motion`;
a pure laser interlock decides, at each measurement slot, whether the laser fires.

Controller (:func:`decide`, :class:`Controller`)
    Each measurement is one of

    - ``no-target``: nothing measured (fewer than two cameras saw the spot);
    - ``out-of-range``: the distance lies outside the working range;
    - ``untrusted``: the interval is wider than ``max_interval_mm`` (the measure is not to be
      trusted: the base does not move on it), or wider than the tolerance band itself
      while the estimate sits inside it (being in position cannot be told);
    - ``in-position``: the whole interval lies within ``target_mm +- tolerance_mm``;
    - ``move``: otherwise, a step of ``gain`` times the error, at most ``max_step_mm``.

    The phase before capture converges when ``settle`` measurements in a row are in
    position, and gives up after ``max_steps`` measurements or ``give_up`` unusable ones in a
    row. During the visit the same rule *holds* the distance: a move goes out only after
    ``patience`` out-of-position measurements in a row (breathing and noise do not shake the
    base).

Interlock (:class:`LaserInterlock`)
    The laser fires only in measurement slots (the source's short exposures every N frames),
    and only while the last measurement found a target within the working range. After a
    miss it is off; it probes once every ``probe_every`` slots, and a probe that finds a
    target in range re-arms it.

Shells
    :class:`SimMotion` moves the simulated rig (:meth:`robot_client.sources.SimSource.move_rig`)
    and gates its laser; :class:`LoggingMotion` logs the commands of file and device sources
    (whose recorded or uncontrolled laser the interlock only reports). :class:`Positioner`
    wires controller, interlock and motion to a source; the daemon calls
    :meth:`Positioner.run_phase` before capture and :meth:`Positioner.observe` on every
    measurement of the visit.

Sign convention: a move of ``delta_mm > 0`` takes the base *away* from the skin (the
laser-to-skin distance grows); ``delta_mm < 0`` approaches it.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from concurrent.futures import Executor
from dataclasses import dataclass, field, replace
from typing import Any, Literal, Protocol

log = logging.getLogger(__name__)

Status = Literal["move", "wait", "in-position", "untrusted", "no-target", "out-of-range"]
Outcome = Literal["converged", "not-converged", "untrusted", "no-target", "skipped"]


@dataclass(frozen=True, slots=True)
class PositioningConfig:
    """How the robot positions itself.

    Attributes
    ----------
    target_mm : float
        The prescribed laser-to-skin distance, mm.
    tolerance_mm : float
        In position when the interval lies within ``target_mm +- tolerance_mm``.
    max_interval_mm : float
        An interval wider than this (mm) is not trusted: no move on it.
    working_range_mm : (float, float)
        Distances the rig measures at all, mm; a target outside is none (laser off).
    gain : float
        Fraction of the error one move corrects (0 < gain <= 1).
    max_step_mm : float
        Largest single move, mm.
    settle : int
        In-position measurements in a row that end the phase.
    max_steps : int
        Measurements the phase may take.
    give_up : int
        Unusable measurements in a row (no target, out of range, untrusted) that end it.
    patience : int
        During the visit: out-of-position measurements in a row before a move.
    probe_every : int
        Measurement slots between the tripped interlock's probes.
    """

    target_mm: float = 600.0
    tolerance_mm: float = 10.0
    max_interval_mm: float = 60.0
    working_range_mm: tuple[float, float] = (300.0, 1500.0)
    gain: float = 0.8
    max_step_mm: float = 200.0
    settle: int = 3
    max_steps: int = 40
    give_up: int = 8
    patience: int = 3
    probe_every: int = 5

    def __post_init__(self) -> None:
        lo, hi = self.working_range_mm
        if not (0 < lo < self.target_mm < hi):
            raise ValueError("the target distance must lie inside the working range")
        if not (self.tolerance_mm > 0 and self.max_interval_mm > 0 and 0 < self.gain <= 1):
            raise ValueError("tolerance and interval must be positive, 0 < gain <= 1")
        if min(self.settle, self.patience, self.probe_every, self.give_up) < 1:
            raise ValueError("settle, patience, probe_every and give_up must be at least 1")


@dataclass(frozen=True, slots=True)
class Measured:
    """A distance with its tolerance interval, mm."""

    distance_mm: float
    low_mm: float
    high_mm: float

    @property
    def width_mm(self) -> float:
        return self.high_mm - self.low_mm

    @classmethod
    def from_result(cls, result: dict[str, Any] | None) -> Measured | None:
        """From :func:`robot_client.pipeline.measure_distance`'s dict (None: nothing)."""
        if not result or result.get("distance_mm") is None:
            return None
        d = float(result["distance_mm"])
        lo, hi = result.get("interval_mm") or (d, d)
        return cls(d, float(lo), float(hi))


@dataclass(frozen=True, slots=True)
class Decision:
    """What one measurement means for the base.

    Attributes
    ----------
    status : str
        See the module docstring (``wait``: out of position, waiting for ``patience``).
    move_mm : float
        The command (0 unless ``status == "move"``); positive: away from the skin.
    error_mm : float or None
        Measured minus prescribed distance.
    width_mm : float or None
        The interval's width.
    """

    status: Status
    move_mm: float = 0.0
    error_mm: float | None = None
    width_mm: float | None = None


def decide(config: PositioningConfig, m: Measured | None) -> Decision:
    """The decision on one measurement (pure, stateless)."""
    if m is None:
        return Decision("no-target")
    lo, hi = config.working_range_mm
    error = m.distance_mm - config.target_mm
    if not lo <= m.distance_mm <= hi:
        return Decision("out-of-range", error_mm=error, width_mm=m.width_mm)
    if m.width_mm > config.max_interval_mm:
        return Decision("untrusted", error_mm=error, width_mm=m.width_mm)
    tol = config.tolerance_mm
    if config.target_mm - tol <= m.low_mm and m.high_mm <= config.target_mm + tol:
        return Decision("in-position", error_mm=error, width_mm=m.width_mm)
    if m.width_mm > 2 * tol and abs(error) <= tol:
        return Decision("untrusted", error_mm=error, width_mm=m.width_mm)
    step = max(-config.max_step_mm, min(config.max_step_mm, -config.gain * error))
    return Decision("move", step, error, m.width_mm)


class Controller:
    """:func:`decide` with the counts the phase and the hold need (pure: no I/O).

    Parameters
    ----------
    config : PositioningConfig
    """

    def __init__(self, config: PositioningConfig) -> None:
        self.config = config
        self.steps = 0
        self.in_row = 0
        self.unusable_row = 0
        self.out_row = 0
        self.untrusted = 0
        self.last: Decision | None = None
        self.measured: Measured | None = None

    @property
    def converged(self) -> bool:
        return self.in_row >= self.config.settle

    @property
    def exhausted(self) -> bool:
        """The phase may take no more measurements."""
        return self.steps >= self.config.max_steps or self.unusable_row >= self.config.give_up

    def _count(self, m: Measured | None, d: Decision) -> None:
        self.steps += 1
        self.last = d
        if m is not None:
            self.measured = m
        self.in_row = self.in_row + 1 if d.status == "in-position" else 0
        unusable = d.status in ("no-target", "out-of-range", "untrusted")
        self.unusable_row = self.unusable_row + 1 if unusable else 0
        self.untrusted += d.status == "untrusted"

    def step(self, m: Measured | None) -> Decision:
        """One measurement of the phase before capture: moves at once."""
        d = decide(self.config, m)
        self._count(m, d)
        return d

    def hold(self, m: Measured | None) -> Decision:
        """One measurement during the visit: a move only after ``patience`` in a row."""
        d = decide(self.config, m)
        if d.status == "move":
            self.out_row += 1
            if self.out_row < self.config.patience:
                d = replace(d, status="wait", move_mm=0.0)
            else:
                self.out_row = 0
        else:
            self.out_row = 0
        self._count(m, d)
        return d


class LaserInterlock:
    """Whether the laser fires at a measurement slot (pure: no I/O).

    Parameters
    ----------
    working_range_mm : (float, float)
        A measured distance in this range is a target.
    probe_every : int
        While tripped, fire once every this many slots.

    Attributes
    ----------
    armed : bool
        The last fired slot measured a target in range (starts False: the first slot
        probes).
    fired, probes : int
        Slots fired in all, and of those while tripped.
    """

    def __init__(self, working_range_mm: tuple[float, float], probe_every: int = 5) -> None:
        if probe_every < 1:
            raise ValueError("probe_every must be at least 1")
        self.working_range_mm = working_range_mm
        self.probe_every = probe_every
        self.armed = False
        self.fired = 0
        self.probes = 0
        self._since_probe = probe_every  # the first slot probes

    def fire(self) -> bool:
        """Called at each measurement slot: fire the laser in this one?"""
        if self.armed:
            self.fired += 1
            return True
        self._since_probe += 1
        if self._since_probe >= self.probe_every:
            self._since_probe = 0
            self.fired += 1
            self.probes += 1
            return True
        return False

    def observe(self, m: Measured | None) -> bool:
        """The measurement of a fired slot; returns :attr:`armed` (changed or not)."""
        lo, hi = self.working_range_mm
        self.armed = m is not None and lo <= m.distance_mm <= hi
        if not self.armed:
            self._since_probe = 0
        return self.armed


# ---------------------------------------------------------------------------- motion


class Motion(Protocol):
    """The robot's base along the laser's axis."""

    async def move(self, delta_mm: float) -> None:
        """Move by ``delta_mm`` (positive: away from the skin) and return once there."""
        ...


class RigLike(Protocol):
    """What :class:`SimMotion` needs of the simulated source."""

    laser_gate: Callable[[], bool] | None

    def move_rig(self, delta_mm: float) -> None: ...


class SimMotion:
    """Moves the simulator's rig (instantly: the next rendered set shows the new distance).

    Parameters
    ----------
    source : SimSource (anything with ``move_rig``)
    """

    def __init__(self, source: RigLike) -> None:
        self.source = source
        self.moved_mm = 0.0
        self.commands = 0

    async def move(self, delta_mm: float) -> None:
        self.source.move_rig(delta_mm)
        self.moved_mm += delta_mm
        self.commands += 1


class LoggingMotion:
    """File and device sources: the base's commands are logged, not executed (at most one
    line per ``every_s``, with the count of those folded in).

    Attributes
    ----------
    commands : list of float
        Every command, mm.
    """

    def __init__(self, every_s: float = 5.0, clock: Callable[[], float] = time.monotonic) -> None:
        self.commands: list[float] = []
        self.every_s = every_s
        self._clock = clock
        self._logged_at: float | None = None
        self._folded = 0

    async def move(self, delta_mm: float) -> None:
        self.commands.append(delta_mm)
        now = self._clock()
        if self._logged_at is not None and now - self._logged_at < self.every_s:
            self._folded += 1
            return
        extra = f" (+{self._folded} more since the last)" if self._folded else ""
        log.info("positioning: base command %+.1f mm (not executed: no motion here)%s",
                 delta_mm, extra)  # fmt: skip
        self._logged_at, self._folded = now, 0


# ---------------------------------------------------------------------------- the shell


@dataclass
class PositioningReport:
    """How the phase before capture ended.

    Attributes
    ----------
    outcome : str
        ``converged``, ``not-converged``, ``untrusted`` (the last measurements' intervals too
        wide to trust), ``no-target`` (none, or out of the working range) or ``skipped`` (a
        source that cannot preview: files and devices).
    steps, moves : int
        Measurements taken, moves commanded.
    moved_mm : float
        Sum of the moves.
    distance_mm : float or None
        The last distance measured, with ``interval_mm``.
    untrusted : int
        Measurements whose interval was too wide.
    """

    outcome: Outcome
    steps: int = 0
    moves: int = 0
    moved_mm: float = 0.0
    distance_mm: float | None = None
    interval_mm: tuple[float, float] | None = None
    untrusted: int = 0
    history: list[Decision] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-able, without the history."""
        return {
            "outcome": self.outcome, "steps": self.steps, "moves": self.moves,
            "moved_mm": round(self.moved_mm, 1), "distance_mm": self.distance_mm,
            "interval_mm": list(self.interval_mm) if self.interval_mm else None,
            "untrusted": self.untrusted,
        }  # fmt: skip


#: Pictures of one set -> :func:`robot_client.pipeline.measure_distance`'s dict or None.
Measure = Callable[[Any], dict[str, Any] | None]


class Positioner:
    """Controller, interlock and motion of one visit.

    Parameters
    ----------
    config : PositioningConfig
    motion : Motion
    source : FrameSource
        A source with ``preview()`` (the simulator) gets a phase before capture; one with a
        ``laser_gate`` attribute gets its laser gated by the interlock.
    measure : callable
        Pictures -> :func:`robot_client.pipeline.measure_distance`'s dict or None (run in
        the executor).
    """

    def __init__(
        self, config: PositioningConfig, motion: Motion, source: Any, measure: Measure
    ) -> None:
        self.config = config
        self.motion = motion
        self.source = source
        self.measure = measure
        self.controller = Controller(config)
        self.hold_controller = Controller(config)
        self.interlock = LaserInterlock(config.working_range_mm, config.probe_every)
        self.gated = hasattr(source, "laser_gate")
        if self.gated:
            source.laser_gate = self.interlock.fire
        self._reported: Status | None = None

    def _note(self, d: Decision, phase: str) -> None:
        """Log the first of each run of a status (distances are not PHI; no per-frame spam:
        a file source is measured on every frame); every move of the phase."""
        if d.status == self._reported and (d.status != "move" or phase == "hold"):
            return
        self._reported = d.status
        width = f"{d.width_mm:.1f}" if d.width_mm is not None else "-"
        error = f"{d.error_mm:+.1f}" if d.error_mm is not None else "-"
        if d.status == "untrusted":
            log.warning("positioning (%s): interval %s mm too wide to trust the distance "
                        "(max %.0f mm, tolerance %.0f mm): not moving", phase, width,
                        self.config.max_interval_mm, self.config.tolerance_mm)  # fmt: skip
        elif d.status in ("no-target", "out-of-range"):
            log.warning("positioning (%s): %s; laser off between probes", phase, d.status)
        else:
            log.info("positioning (%s): %s, error %s mm, interval %s mm, move %+.1f mm",
                     phase, d.status, error, width, d.move_mm)  # fmt: skip

    def _observe_laser(self, m: Measured | None) -> None:
        was = self.interlock.armed
        now = self.interlock.observe(m)
        if was != now:
            how = "" if self.gated else " (not controlled here: the recording's laser)"
            log.info("laser interlock: %s%s", "armed" if now else "tripped, laser off", how)

    async def run_phase(self, executor: Executor | None = None) -> PositioningReport:
        """Position before capture: preview, measure, move, until converged or given up."""
        preview = getattr(self.source, "preview", None)
        if not callable(preview):
            log.info("positioning: the source cannot preview; holding on the visit's measures")
            return PositioningReport("skipped")
        loop = asyncio.get_running_loop()
        c = self.controller
        report = PositioningReport("not-converged")
        while not c.converged and not c.exhausted:
            pictures = await loop.run_in_executor(executor, preview)
            if not any(p.laser_on for p in pictures):  # the interlock kept the laser off
                d = c.step(None)
                report.history.append(d)
                continue
            try:
                result = await loop.run_in_executor(executor, self.measure, pictures)
            except Exception as exc:  # a failed measurement is no measurement
                log.warning("positioning: measurement failed: %s", type(exc).__name__)
                result = None
            m = Measured.from_result(result)
            self._observe_laser(m)
            d = c.step(m)
            report.history.append(d)
            self._note(d, "phase")
            if d.status == "move":
                await self.motion.move(d.move_mm)
                report.moves += 1
                report.moved_mm += d.move_mm
        report.steps, report.untrusted = c.steps, c.untrusted
        if c.measured is not None:
            report.distance_mm = round(c.measured.distance_mm, 1)
            report.interval_mm = (round(c.measured.low_mm, 1), round(c.measured.high_mm, 1))
        if c.converged:
            report.outcome = "converged"
        elif c.last is not None and c.last.status == "untrusted":
            report.outcome = "untrusted"
        elif c.last is not None and c.last.status in ("no-target", "out-of-range"):
            report.outcome = "no-target"
        log.info("positioning: %s after %d measurements, %d moves (%+.1f mm), at %s mm %s",
                 report.outcome, report.steps, report.moves, report.moved_mm,
                 report.distance_mm, report.interval_mm)  # fmt: skip
        return report

    async def observe(self, result: dict[str, Any] | None) -> Decision:
        """A measurement of the visit (a laser set): interlock, then hold the distance."""
        m = Measured.from_result(result)
        self._observe_laser(m)
        d = self.hold_controller.hold(m)
        if d.status != "wait":
            self._note(d, "hold")
        if d.status == "move":
            try:
                await self.motion.move(d.move_mm)
            except Exception as exc:  # a base that refuses must not stop the visit
                log.error("positioning: the base refused a move: %s", type(exc).__name__)
        return d


def settings_config(settings: Any) -> PositioningConfig:
    """The :class:`PositioningConfig` of :class:`robot_client.config.RobotSettings`."""
    lo, hi = settings.working_range_mm
    return PositioningConfig(
        target_mm=settings.target_distance_mm,
        tolerance_mm=settings.distance_tolerance_mm,
        max_interval_mm=settings.max_interval_mm,
        working_range_mm=(float(lo), float(hi)),
        max_steps=settings.positioning_steps,
    )


def positioner_for(source: Any, config: PositioningConfig, measure: Measure) -> Positioner:
    """The positioner of ``source``: the simulated rig moves, the others log."""
    motion: Motion = SimMotion(source) if hasattr(source, "move_rig") else LoggingMotion()
    return Positioner(config, motion, source, measure)
