"""De-interlacing by field interpolation (seed section 3.1, eqs. 6-7).

Rows are counted from 0; the top field is the even rows (0, 2, 4, ...), the bottom field the
odd rows. "Bob" de-interlacing turns each interlaced frame into two progressive frames at
twice the rate: each field keeps its own rows and the missing rows are interpolated from
that field alone (intra-field). Borders: field rows are mirrored without repeating the edge
row (numpy ``reflect``, OpenCV ``BORDER_REFLECT_101``).

Methods (all 8-bit in, 8-bit out):

``motion-adaptive`` (the default)
    Uses the neighbouring fields: FFmpeg bwdif's motion test and temporal prediction with
    a Lanczos-4 intra interpolator (:mod:`shared.vision.adaptive`). Streaming only
    (:class:`Deinterlacer`): output lags the input by two fields.
``seed-sinc8``
    eq. (6) in floating point: the 8-tap truncated sinc normalised to sum 1,
    ``(105/152) * [-1/7, 1/5, -1/3, 1, 1, -1/3, 1/5, -1/7]``, rounded to nearest.
``seed-int``
    eq. (7) with the rounding fixed (SEED-NOTES): ``floor((-10 a + 14 b - 23 c + 69 d + 69 e
    - 23 f + 14 g - 10 h + 50) / 100)`` clipped to 0..255 (the seed's ``+30`` biased every
    interpolated pixel down by 0.2 levels).
``lanczos4``
    The 8-tap Lanczos-4 kernel (the windowed sinc), intra-field, float, rounded.
``linear``, ``line-double``
    Baselines: the mean of the two neighbouring field rows; repeating the row above.

Frames are (H, W) or (H, W, C) uint8 arrays; the filter runs down axis 0, so colour channels
and 4:2:0 chroma planes (passed separately) are handled alike.
"""

from __future__ import annotations

import sys
import threading
from collections.abc import Iterable, Iterator
from typing import Any, Literal

import cv2
import numpy as np
from numpy.typing import NDArray

from shared.errors import InputError
from shared.vision.adaptive import interpolate_missing, mirror_index

FieldOrder = Literal["tff", "bff"]
Frame = NDArray[np.uint8]

#: eq. (6): 4 taps above and 4 below the missing row, in field-row order K-3 .. K+4.
SINC8_TAPS = (105.0 / 152.0) * np.array(
    [-1 / 7, 1 / 5, -1 / 3, 1.0, 1.0, -1 / 3, 1 / 5, -1 / 7], dtype=np.float64
)
#: eq. (7): the integer taps (they sum to 100) and the corrected rounding offset.
INT_TAPS = np.array([-10, 14, -23, 69, 69, -23, 14, -10], dtype=np.int32)
INT_ROUNDING = 50
_LX = np.arange(8) - 3.5
#: Lanczos-4 (a = 4) at the half-integer offsets -3.5 .. 3.5, normalised to sum 1.
LANCZOS4_TAPS = np.sinc(_LX) * np.sinc(_LX / 4.0) / np.sum(np.sinc(_LX) * np.sinc(_LX / 4.0))
DEFAULT_METHOD = "motion-adaptive"
#: Methods that use one field only (usable frame by frame through :func:`bob`).
INTRA_METHODS = ("seed-sinc8", "seed-int", "lanczos4", "linear", "line-double")
METHODS = (DEFAULT_METHOD, *INTRA_METHODS)
#: The most memory (bytes) the output frame pool keeps for reuse: about two seconds of
#: bobbed 1080p (60 frames/s at 2 MB each); frames beyond it are plain arrays.
POOL_BYTES = 256 << 20


class DeinterlaceError(InputError):
    """A frame or an option the de-interlacer cannot take."""


def split_fields(frame: Frame) -> tuple[Frame, Frame]:
    """(top, bottom): the even rows and the odd rows."""
    return frame[0::2], frame[1::2]


def weave(top: Frame, bottom: Frame) -> Frame:
    """Interleave two fields back into one frame (top rows first)."""
    if top.shape[1:] != bottom.shape[1:] or not 0 <= top.shape[0] - bottom.shape[0] <= 1:
        raise DeinterlaceError("fields do not belong to one frame (shapes differ)")
    out = np.empty((top.shape[0] + bottom.shape[0], *top.shape[1:]), dtype=top.dtype)
    out[0::2], out[1::2] = top, bottom
    return out


def _check(frame: Frame) -> None:
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8:
        raise DeinterlaceError("frames must be uint8 arrays")
    if frame.ndim not in (2, 3) or frame.shape[0] < 2 or frame.shape[1] < 1:
        raise DeinterlaceError(f"frame shape {frame.shape} is not (H>=2, W) or (H, W, C)")


def _missing_rows(field: Frame, first_offset: int, count: int, method: str) -> Frame:
    """Interpolate ``count`` rows, the j-th lying between field rows ``j + first_offset`` and
    ``j + first_offset + 1`` (field coordinates; out-of-range rows mirrored)."""
    # Field rows needed: from first_offset - 3 to first_offset + count + 3 (taps K-3..K+4).
    lo, hi = first_offset - 3, first_offset + count + 4
    rows = field[mirror_index(np.arange(lo, hi), field.shape[0])]  # row r is field row lo + r
    if method == "line-double":
        return np.array(rows[3 : 3 + count], dtype=np.uint8)
    if method == "linear":
        a = rows[3 : 3 + count].astype(np.uint16)
        b = rows[4 : 4 + count].astype(np.uint16)
        return ((a + b + 1) >> 1).astype(np.uint8)
    if method in ("seed-sinc8", "lanczos4"):
        taps = SINC8_TAPS if method == "seed-sinc8" else LANCZOS4_TAPS
        acc = _vertical_taps(rows, taps, cv2.CV_64F, count)
        return np.asarray(np.clip(np.rint(acc), 0, 255), dtype=np.uint8)
    if method == "seed-int":
        # Integer taps on 8-bit data: every partial sum is an integer below 2^24, so float32
        # holds it exactly and the result is bit-exact integer arithmetic.
        iacc = _vertical_taps(rows, INT_TAPS.astype(np.float32), cv2.CV_32F, count)
        # Division of exact integers below 2^24 by 100 in float32, then floor: exact (the
        # quotient needs 8 integer bits and resolves 0.01 steps with 16 to spare).
        quotient = np.floor(np.divide(iacc + INT_ROUNDING, np.float32(100)))
        return np.asarray(np.clip(quotient, 0, 255), np.uint8)
    raise DeinterlaceError(f"unknown method {method!r}")


def check_method(method: str, intra: bool = False) -> None:
    """Raise :class:`DeinterlaceError` unless ``method`` is known (and intra, if asked)."""
    names = INTRA_METHODS if intra else METHODS
    if method not in names:
        hint = " (it needs neighbouring fields: use Deinterlacer)" if method in METHODS else ""
        raise DeinterlaceError(f"unknown method {method!r}{hint}; use one of {', '.join(names)}")


def _vertical_taps(rows: Frame, taps: NDArray[Any], depth: int, count: int) -> NDArray[Any]:
    """``out[r] = sum_j taps[j] * rows[r + j]`` for r < count, by OpenCV's ``filter2D`` in
    ``depth`` (CV_32F or CV_64F); ``rows`` is the padded field, (n, W) or (n, W, C)."""
    kernel: NDArray[Any] = np.asarray(taps, dtype=np.float64).reshape(-1, 1)
    if depth == cv2.CV_32F:
        kernel = kernel.astype(np.float32)
    planes = rows if rows.ndim == 2 else rows.reshape(rows.shape[0], -1)
    out = cv2.filter2D(planes, depth, kernel, anchor=(0, 0), borderType=cv2.BORDER_CONSTANT)
    return np.asarray(out[:count].reshape((count, *rows.shape[1:])))


def interpolate_field(frame: Frame, parity: int, method: str = "seed-int") -> Frame:
    """The progressive frame made from one field of ``frame``.

    Parameters
    ----------
    frame : (H, W) or (H, W, C) ndarray of uint8
        The interlaced frame.
    parity : {0, 1}
        0 keeps the top field (even rows), 1 the bottom field (odd rows).
    method : str
        One of :data:`METHODS`.
    """
    _check(frame)
    check_method(method, intra=True)
    if parity not in (0, 1):
        raise DeinterlaceError("parity must be 0 (top field) or 1 (bottom field)")
    h = frame.shape[0]
    field = frame[parity::2]
    out = np.empty_like(frame)
    out[parity::2] = field
    missing = len(range(1 - parity, h, 2))
    # Top field: missing row 2m+1 lies between field rows m and m+1 (offset 0).
    # Bottom field: missing row 2m lies between field rows m-1 and m (offset -1).
    out[1 - parity :: 2] = _missing_rows(field, -parity, missing, method)
    return out


def _first_parity(order: str) -> int:
    if order not in ("tff", "bff"):
        raise DeinterlaceError("field order must be 'tff' or 'bff'")
    return 0 if order == "tff" else 1


def bob(frame: Frame, method: str = "seed-int", order: FieldOrder = "tff") -> tuple[Frame, Frame]:
    """The two progressive frames of one interlaced frame, in display order (intra methods)."""
    first = _first_parity(order)
    return interpolate_field(frame, first, method), interpolate_field(frame, 1 - first, method)


class FramePool:
    """Output frames recycled once nothing refers to them (as FFmpeg's ``AVBufferPool``).

    A fresh array costs the kernel a page fault per 4 KiB page (or, for the 4 MiB and larger
    allocations numpy maps with transparent huge pages, a synchronous compaction where the
    system has ``defrag=madvise``): ~0.1-0.3 s per second of 1080p output, more than the
    de-interlacing itself. The pool hands out the arrays it already owns once no one else
    holds a reference to them (nor to any view of them: a view holds its base), so a stream
    whose consumer lets frames go runs without touching the allocator. Thread-safe; one pool
    serves every :class:`Deinterlacer` of the process.

    Parameters
    ----------
    max_bytes : int
        The most memory (bytes) the pool keeps; a frame needed beyond it is a plain array,
        freed as usual.
    """

    def __init__(self, max_bytes: int = POOL_BYTES) -> None:
        self.max_bytes = max_bytes
        self._frames: list[Frame] = []
        self._bytes = 0
        self._lock = threading.Lock()

    def take(self, shape: tuple[int, ...]) -> Frame:
        """An uninitialised C-contiguous uint8 array of ``shape`` that no one else holds.

        A new array is kept for reuse within the budget, after the unheld frames of the
        longest-unused shapes are let go to make room for it (a stream changing its frame
        size, or a process moving on to another stream, does not leave the pool full of
        frames no one will ask for).
        """
        with self._lock:
            frames = self._frames
            for i in range(len(frames)):
                frame = frames[i]
                if frame.shape == shape and sys.getrefcount(frame) <= _UNHELD:
                    frames.append(frames.pop(i))  # most recently handed out last
                    return frame
            new: Frame = np.empty(shape, dtype=np.uint8)
            i = 0
            while self._bytes + new.nbytes > self.max_bytes and i < len(frames):
                frame = frames[i]
                if sys.getrefcount(frame) <= _UNHELD:  # oldest first
                    self._bytes -= frame.nbytes
                    del frames[i]
                else:
                    i += 1
                del frame
            if self._bytes + new.nbytes <= self.max_bytes:
                frames.append(new)
                self._bytes += new.nbytes
            return new

    def __len__(self) -> int:
        return len(self._frames)


def _unheld_refcount() -> int:
    """``sys.getrefcount`` of a pooled frame that only the pool's list holds, measured the
    way :meth:`FramePool.take` measures it (the list, the loop's name, the call's argument)."""
    frames = [np.empty(1, np.uint8)]
    for i in range(1):
        frame = frames[i]
        return sys.getrefcount(frame)
    raise AssertionError  # pragma: no cover


_UNHELD = _unheld_refcount()
#: The process's output frame pool.
FRAME_POOL = FramePool()


class Deinterlacer:
    """Streaming bob for every method: push interlaced frames, take progressive frames.

    Each pushed frame adds two fields; each field becomes one output frame, in display
    order. Intra methods answer at once; ``motion-adaptive`` needs the two following
    fields, so it answers two fields late and :meth:`flush` returns the rest (at the ends
    of the stream the missing neighbours are mirrored in time).

    Parameters
    ----------
    method : str
        One of :data:`METHODS`.
    order : {"tff", "bff"}
        Which field was captured first.
    """

    def __init__(self, method: str = DEFAULT_METHOD, order: FieldOrder = "tff") -> None:
        check_method(method)
        self.method = method
        self._first = _first_parity(order)
        self._fields: dict[int, tuple[Frame, int]] = {}  # field index -> (frame, parity)
        self._received = 0  # fields pushed
        self._emitted = 0  # fields returned
        self._shape: tuple[int, ...] | None = None

    def push(self, frame: Frame) -> list[Frame]:
        """Add one interlaced frame; return the progressive frames now ready."""
        _check(frame)
        if self._shape is None:
            self._shape = frame.shape
        elif frame.shape != self._shape:
            raise DeinterlaceError(f"frame shape {frame.shape} differs from {self._shape}")
        if self.method in INTRA_METHODS:
            first = self._first
            return [interpolate_field(frame, p, self.method) for p in (first, 1 - first)]
        for parity in (self._first, 1 - self._first):
            self._fields[self._received] = (frame, parity)
            self._received += 1
        ready = []
        while self._emitted + 2 < self._received:
            ready.append(self._emit(self._emitted))
        return ready

    def flush(self) -> list[Frame]:
        """Return the frames still held back (end of stream)."""
        ready = []
        while self._emitted < self._received:
            ready.append(self._emit(self._emitted))
        return ready

    def _emit(self, j: int) -> Frame:
        last = self._received - 1

        def field(k: int) -> int:
            if k < 0:
                k += 2
            if k > last:
                k -= 2
            return min(max(k, 0), last)

        frame, parity = self._fields[j]
        around = [self._fields[field(j + k)][0] for k in (-2, -1, 0, 1, 2)]
        out = FRAME_POOL.take(frame.shape)
        if frame.ndim == 2:  # the kernel copies the kept rows too, beside the new ones
            interpolate_missing(tuple(around), parity, out, keep=True)  # type: ignore[arg-type]
        else:  # one channel at a time, each as a plane of its own (unit-stride rows)
            plane = FRAME_POOL.take(frame.shape[:2])
            for c in range(frame.shape[2]):
                channels = tuple(f[..., c] for f in around)
                interpolate_missing(channels, parity, plane, keep=True)  # type: ignore[arg-type]
                out[..., c] = plane
        self._emitted = j + 1
        for old in [k for k in self._fields if k < j - 1]:
            del self._fields[old]
        return out


def deinterlace(
    frames: Iterable[Frame], method: str = DEFAULT_METHOD, order: FieldOrder = "tff"
) -> Iterator[Frame]:
    """Progressive frames (two per interlaced frame, display order) of a frame sequence."""
    engine = Deinterlacer(method, order)
    for frame in frames:
        yield from engine.push(frame)
    yield from engine.flush()


def interlace(frames: Iterable[Frame], order: FieldOrder = "tff") -> Iterator[Frame]:
    """Interlaced frames cut from a progressive sequence: frame k takes its first field from
    progressive frame 2k and its second from 2k+1 (odd heights lose their last row; an
    odd frame at the end is dropped). The ground truth of output field j is input frame j."""
    first = _first_parity(order)
    pending: Frame | None = None
    for frame in frames:
        _check(frame)
        frame = frame[: frame.shape[0] // 2 * 2]
        if pending is None:
            pending = frame
            continue
        out = pending.copy()
        out[1 - first :: 2] = frame[1 - first :: 2]
        pending = None
        yield out
