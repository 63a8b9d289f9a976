"""The receiver's jitter buffer: access-unit fragments in any order -> frames in order.

Packets enter with their arrival time; duplicates are dropped; a frame is *complete* when all
``count`` fragments are there, *on time* when that happens within ``deadline`` seconds of
the arrival of its first packet. Frames leave in frame-number order: :meth:`JitterBuffer.pop`
hands out the next frame once it is complete, or skips it once its deadline has passed.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.protocol.payload import Fragment


@dataclass(slots=True)
class Frame:
    """One access unit being assembled.

    Attributes
    ----------
    number : int
        Extended frame number (decode order).
    timestamp : int
        RTP timestamp.
    first_seq : int
        Extended sequence number of fragment 0.
    count : int
        Fragments.
    key : bool
        A decoder refresh point.
    first_arrival : float
        Seconds, arrival of its first packet (whichever fragment).
    completed : float or None
        When the last missing fragment arrived.
    """

    number: int
    timestamp: int
    first_seq: int
    count: int
    key: bool
    first_arrival: float
    parts: dict[int, bytes] = field(default_factory=dict)
    completed: float | None = None

    @property
    def data(self) -> bytes:
        return b"".join(self.parts[i] for i in range(self.count))

    def missing(self) -> list[int]:
        """Extended sequence numbers of the fragments not there yet."""
        return [self.first_seq + i for i in range(self.count) if i not in self.parts]


@dataclass(slots=True)
class JitterStats:
    duplicates: int = 0
    inconsistent: int = 0
    complete: int = 0
    late: int = 0
    lost: int = 0
    latency: list[float] = field(default_factory=list)


class JitterBuffer:
    """Frames by number, released in order; a frame skipped incomplete at its deadline
    still counts as *late* (not lost) if its last fragment arrives afterwards.

    Parameters
    ----------
    deadline : float
        Seconds from a frame's first packet by which it must be complete.
    """

    def __init__(self, deadline: float = 0.2) -> None:
        self.deadline = deadline
        self.frames: dict[int, Frame] = {}
        #: Frames skipped incomplete, kept a while: one that completes later counts as late.
        self.expired: dict[int, Frame] = {}
        self.stats = JitterStats()
        self._next: int | None = None
        self._highest = -1

    def _extend(self, number: int) -> int:
        if self._highest < 0:
            return number
        base = self._highest
        delta = ((number - base + 0x8000) & 0xFFFF) - 0x8000
        return base + delta

    def push(self, fragment: Fragment, ext_seq: int, timestamp: int, now: float) -> Frame | None:
        """Add one fragment; returns the frame when this fragment completed it."""
        number = self._extend(fragment.frame)
        if self._next is not None and number < self._next:
            self._late_fragment(number, fragment, now)
            return None
        self._highest = max(self._highest, number)
        if self._next is None:
            self._next = number
        frame = self.frames.get(number)
        first_seq = ext_seq - fragment.index
        if frame is None:
            frame = self.frames[number] = Frame(
                number, timestamp, first_seq, fragment.count, fragment.key, now
            )
        elif frame.count != fragment.count or frame.first_seq != first_seq:
            self.stats.inconsistent += 1
            return None
        if fragment.index in frame.parts:
            self.stats.duplicates += 1
            return None
        frame.parts[fragment.index] = fragment.data
        if len(frame.parts) == frame.count and frame.completed is None:
            frame.completed = now
            return frame
        return None

    def _late_fragment(self, number: int, fragment: Fragment, now: float) -> None:
        frame = self.expired.get(number)
        if frame is None or fragment.index in frame.parts:
            self.stats.duplicates += 1  # a frame already handed out, or a repeated fragment
            return
        frame.parts[fragment.index] = fragment.data
        if len(frame.parts) == frame.count:
            frame.completed = now
            del self.expired[number]
            self.stats.lost -= 1
            self.stats.late += 1

    def pop(self, now: float, flush: bool = False) -> list[tuple[Frame, str]]:
        """Frames leaving the buffer in order, each with its fate: ``complete`` (on time),
        ``late`` or ``lost``. ``flush`` ends the stream: everything left goes."""
        out: list[tuple[Frame, str]] = []
        while self._next is not None and self._next <= self._highest:
            frame = self.frames.get(self._next)
            if frame is not None and frame.completed is not None:
                on_time = frame.completed - frame.first_arrival <= self.deadline
                fate = "complete" if on_time else "late"
            elif flush:
                fate = "lost"
            elif frame is not None and now - frame.first_arrival <= self.deadline:
                break  # still within its deadline: wait
            elif frame is None and not self._later_expired(now):
                break  # nothing of it yet; wait until a later frame's deadline passes
            else:
                fate = "lost"
            if frame is None:
                frame = Frame(self._next, 0, -1, 0, False, now)
            else:
                del self.frames[self._next]
                if fate == "lost" and not flush:
                    self.expired[frame.number] = frame
                    while len(self.expired) > 256:
                        del self.expired[min(self.expired)]
            self._count(frame, fate)
            out.append((frame, fate))
            self._next += 1
        return out

    def _later_expired(self, now: float) -> bool:
        assert self._next is not None
        later = [f for n, f in self.frames.items() if n > self._next]
        return bool(later) and now - min(f.first_arrival for f in later) > self.deadline

    def _count(self, frame: Frame, fate: str) -> None:
        if fate == "complete":
            self.stats.complete += 1
        elif fate == "late":
            self.stats.late += 1
        else:
            self.stats.lost += 1
