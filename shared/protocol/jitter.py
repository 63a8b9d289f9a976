"""The receiver's jitter buffer: access-unit fragments in any order -> frames in order.

Packets enter with their arrival time; duplicates are dropped; a frame is *complete* when all
``count`` fragments are there, *on time* when that happens within ``deadline`` seconds of
the arrival of its first packet. Frames leave in frame-number order: :meth:`JitterBuffer.pop`
hands out the next frame once it is complete, or skips it once its deadline has passed.

Frame numbers travel as 16 bits (:mod:`~shared.protocol.payload`); the buffer extends them,
the first one to the value nearest ``origin`` (the stream's announced first index), later
ones to the value nearest the highest seen so far.

A frame number the sender never used (its source dropped a frame, so the index jumps) is a
*gap*, not a loss: when the frames on either side of missing numbers are adjacent in
sequence-number space (any fragment tells the sequence numbers its frame spans), nothing
was sent in between, and the buffer moves past the gap at once, without counting it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from shared.protocol.payload import Fragment

#: Frames skipped incomplete that are kept a while: one that completes later is *late*.
EXPIRED_KEPT = 256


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
        Extended sequence number of fragment 0 (-1 for a placeholder of a frame of which
        nothing arrived).
    count : int
        Fragments.
    key : bool
        A decoder refresh point.
    first_arrival : float
        Seconds, arrival of its first packet (whichever fragment).
    completed : float or None
        Seconds, when the last missing fragment arrived.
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
        """The access unit (only meaningful once complete)."""
        return b"".join(self.parts[i] for i in range(self.count))

    @property
    def last_seq(self) -> int:
        """Extended sequence number of the frame's last fragment."""
        return self.first_seq + self.count - 1

    def missing(self) -> list[int]:
        """Extended sequence numbers of the fragments not there yet."""
        return [self.first_seq + i for i in range(self.count) if i not in self.parts]


@dataclass(slots=True)
class JitterStats:
    """Counts of the frames that left the buffer, and of refused fragments.

    Attributes
    ----------
    duplicates, inconsistent : int
        Fragments refused: already there (or of a frame already out), or disagreeing with
        their frame's shape.
    complete, late, lost : int
        Frames out on time, out after their deadline, never completed.
    gaps : int
        Frame numbers the sender skipped (no packets were sent for them; not lost).
    """

    duplicates: int = 0
    inconsistent: int = 0
    complete: int = 0
    late: int = 0
    lost: int = 0
    gaps: int = 0


class JitterBuffer:
    """Frames by number, released in order; a frame skipped incomplete at its deadline
    still counts as *late* (not lost) if its last fragment arrives afterwards, and
    :meth:`pop` then hands it out (the one exception to frame order).

    Parameters
    ----------
    deadline : float
        Seconds from a frame's first packet by which it must be complete.
    origin : int
        The expected first frame number (extended): the first 16-bit number seen extends
        to the value nearest it (never below 0).
    """

    def __init__(self, deadline: float = 0.2, origin: int = 0) -> None:
        self.deadline = deadline
        self.origin = origin
        self.frames: dict[int, Frame] = {}
        #: Frames skipped incomplete, kept a while: one that completes later counts as late.
        self.expired: dict[int, Frame] = {}
        self.stats = JitterStats()
        self._next: int | None = None
        self._highest: int | None = None
        #: Extended sequence number of the last fragment of the last frame out (None: not
        #: known, e.g. a frame of which nothing arrived).
        self._released_end: int | None = None
        self._late_done: list[Frame] = []

    @property
    def pending(self) -> bool:
        """Whether frames wait in the buffer (open, or complete behind an open one) or a
        late completion waits to be handed out: :meth:`pop` may have work."""
        return bool(self.frames) or bool(self._late_done)

    @property
    def next_number(self) -> int | None:
        """The extended number of the next frame to leave (None before any fragment)."""
        return self._next

    def _extend(self, number: int) -> int:
        if self._highest is None:
            value = self.origin + ((number - self.origin + 0x8000) & 0xFFFF) - 0x8000
            return value if value >= 0 else value + 0x10000  # indices are never negative
        # later numbers: nearest the highest (an old one may come out below the next frame
        # to leave, even negative: it is a late fragment)
        return self._highest + ((number - self._highest + 0x8000) & 0xFFFF) - 0x8000

    def push(self, fragment: Fragment, ext_seq: int, timestamp: int, now: float) -> Frame | None:
        """Add one fragment; returns the frame when this fragment completed it in time to
        leave in order (a frame completed after being skipped leaves through :meth:`pop`)."""
        number = self._extend(fragment.frame)
        if self._next is not None and number < self._next:
            self._late_fragment(number, fragment, ext_seq, now)
            return None
        if self._highest is None or number > self._highest:
            self._highest = number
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

    def _late_fragment(self, number: int, fragment: Fragment, ext_seq: int, now: float) -> None:
        frame = self.expired.get(number)
        if frame is None or fragment.index in frame.parts:
            self.stats.duplicates += 1  # a frame already handed out, or a repeated fragment
            return
        if frame.count != fragment.count or frame.first_seq != ext_seq - fragment.index:
            self.stats.inconsistent += 1
            return
        frame.parts[fragment.index] = fragment.data
        if len(frame.parts) == frame.count:
            frame.completed = now
            del self.expired[number]
            self.stats.lost -= 1
            self.stats.late += 1
            self._late_done.append(frame)

    def pop(self, now: float, flush: bool = False) -> list[tuple[Frame, str]]:
        """Frames leaving the buffer, each with its fate: ``complete`` (on time), ``late``
        or ``lost`` (a placeholder with no data when nothing of it arrived).

        Frames leave in frame-number order, except a frame that completes after it was
        skipped as lost: it leaves (``late``) at the next call. Skipped frame numbers (a
        gap at the source) do not appear. ``flush`` ends the stream: everything left goes.
        """
        out: list[tuple[Frame, str]] = [(f, "late") for f in self._late_done]
        self._late_done.clear()
        while self._next is not None and self._highest is not None and self._next <= self._highest:
            frame = self.frames.get(self._next)
            if frame is None and self._skip_gap():
                continue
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
                self._released_end = None
            else:
                del self.frames[self._next]
                self._released_end = frame.last_seq
                if fate == "lost" and not flush:
                    self.expired[frame.number] = frame
                    while len(self.expired) > EXPIRED_KEPT:
                        del self.expired[min(self.expired)]
            self._count(fate)
            out.append((frame, fate))
            self._next += 1
        return out

    def _skip_gap(self) -> bool:
        """Whether the missing next frame number and those up to the next frame present
        were never sent (that frame starts right after the last one out); moves past
        them."""
        assert self._next is not None
        if self._released_end is None:
            return False
        following = min((n for n in self.frames if n > self._next), default=None)
        if following is None or self.frames[following].first_seq != self._released_end + 1:
            return False
        self.stats.gaps += following - self._next
        self._next = following
        return True

    def _later_expired(self, now: float) -> bool:
        assert self._next is not None
        later = [f.first_arrival for n, f in self.frames.items() if n > self._next]
        return bool(later) and now - min(later) > self.deadline

    def _count(self, fate: str) -> None:
        if fate == "complete":
            self.stats.complete += 1
        elif fate == "late":
            self.stats.late += 1
        else:
            self.stats.lost += 1
