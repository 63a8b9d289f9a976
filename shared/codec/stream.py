"""A composite stream decoded as it arrives: from a key unit on, resynchronised after a gap.

Stored frames are decoded from their key unit (``file_server.frames``); a live viewer has
no store to go back to: it sees the units in arrival order, may join mid-GOP and may miss
units (a slow viewer's relay skips to the next key unit, a late unit is never relayed).
:class:`StreamDecoder` decodes such a sequence with :class:`~shared.codec.composite.
CompositeDecoder` and waits for the next key unit whenever it cannot go on: before the first
key unit, after a gap in the coded picture numbers (the composite header's ``frame``, which
counts every coded picture of the stream) and after a damaged unit. Nothing here blocks or
does I/O; callers run :meth:`StreamDecoder.decode` off their event loop.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from shared.codec.composite import MAGIC, CompositeDecoder
from shared.codec.errors import CodecError
from shared.codec.lossy import MissingReference
from shared.codec.planes import Planes

_FRAME_NUMBER = struct.Struct(">I")  # the composite header's frame number, at byte 4


def composite_frame_number(unit: bytes) -> int:
    """The coded picture number of a composite unit (its header's ``frame``).

    Parameters
    ----------
    unit : bytes
        One composite unit (``shared.codec.composite`` layout).

    Returns
    -------
    int
        The picture's number in coding order (consecutive within a stream).

    Raises
    ------
    CodecError
        Too short to hold a composite header, or another magic.
    """
    if len(unit) < 8:
        raise CodecError("a unit too short to be a composite picture")
    if unit[:2] != MAGIC:
        raise CodecError("not a telemed composite unit (bad magic)")
    return int(_FRAME_NUMBER.unpack_from(unit, 4)[0])


@dataclass(frozen=True)
class StreamPicture:
    """One decoded picture of a live stream.

    Attributes
    ----------
    index : int
        The source frame index the unit came with.
    frame : int
        Its coded picture number.
    planes : list of ndarray
        The 4:2:0 planes (Y (h, w), U and V (h/2, w/2)), uint8.
    mask : ndarray of bool or None
        Luma-sized: True where the ROI is exact; None for a picture coded lossy only.
    key : bool
        Decoded from a key unit.
    """

    index: int
    frame: int
    planes: Planes
    mask: NDArray[np.bool_] | None
    key: bool


@dataclass
class StreamCounts:
    """What a :class:`StreamDecoder` did with its units.

    Attributes
    ----------
    decoded : int
        Pictures decoded.
    waiting : int
        Units skipped while waiting for a key unit.
    gaps : int
        Breaks in the coded picture numbers (units never received).
    errors : int
        Units that did not decode (damaged, or a reference missing).
    resyncs : int
        Key units decoding (re)started from.
    """

    decoded: int = 0
    waiting: int = 0
    gaps: int = 0
    errors: int = 0
    resyncs: int = 0

    def as_dict(self) -> dict[str, int]:
        """The counts by name."""
        return {
            "decoded": self.decoded,
            "waiting": self.waiting,
            "gaps": self.gaps,
            "errors": self.errors,
            "resyncs": self.resyncs,
        }


@dataclass
class StreamDecoder:
    """Decode one camera's composite units in arrival order.

    Attributes
    ----------
    counts : StreamCounts
        Decoded, skipped, gaps, errors, resynchronisations.

    Examples
    --------
    >>> dec = StreamDecoder()  # doctest: +SKIP
    >>> for unit in relayed:  # doctest: +SKIP
    ...     picture = dec.decode(unit.data, unit.key, unit.index)
    ...     if picture is None and dec.lost_sync:
    ...         ask_for_a_key_unit()
    """

    counts: StreamCounts = field(default_factory=StreamCounts)
    _decoder: CompositeDecoder | None = None
    _last: int | None = None
    _lost: bool = False

    @property
    def synced(self) -> bool:
        """Whether the next consecutive unit can be decoded (a key unit was decoded and
        nothing was missed since)."""
        return self._decoder is not None

    @property
    def lost_sync(self) -> bool:
        """Whether the last call lost the stream (a gap or an undecodable unit): the caller
        may ask the sender for a key unit. Cleared by the next call."""
        return self._lost

    def reset(self) -> None:
        """Forget the stream: decoding starts again at the next key unit."""
        self._decoder = None
        self._last = None

    def decode(self, data: bytes, key: bool, index: int) -> StreamPicture | None:
        """Decode the next unit received.

        Parameters
        ----------
        data : bytes
            One composite unit.
        key : bool
            Whether the sender flagged it a key unit.
        index : int
            Its source frame index (carried through to the picture).

        Returns
        -------
        StreamPicture or None
            The picture, or ``None`` while waiting for a key unit (before the first, after
            a gap or an error: then :attr:`lost_sync` is true for this call).
        """
        self._lost = False
        try:
            number = composite_frame_number(data)
        except CodecError:
            self._fail()
            return None
        if self._decoder is not None and self._last is not None and number != self._last + 1:
            self.counts.gaps += 1
            self._lost = True
            self.reset()
        if self._decoder is None:
            if not key:
                self.counts.waiting += 1
                return None
            self._decoder = CompositeDecoder()
            self.counts.resyncs += 1
        try:
            picture = self._decoder.decode(data)
        except (CodecError, MissingReference):
            self._fail()
            return None
        self._last = number
        self._lost = False  # a gap healed at once by this key unit
        self.counts.decoded += 1
        return StreamPicture(index, number, picture.planes, picture.mask, key)

    def _fail(self) -> None:
        self.counts.errors += 1
        self._lost = True
        self.reset()
