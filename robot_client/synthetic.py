"""A synthetic robot for load: four cameras of tiny pictures and encoders of random bytes.

``open_source("synthetic:BITRATE[:FPS]")`` (e.g. ``synthetic:4e6:30``) gives a
:class:`SyntheticSource`: ``cameras`` (4) pictures of 64x48 per set, the same planes every
time (capture costs nothing), paced in real time at FPS (default 30) for ``visit_seconds``,
laser off. Its :meth:`~SyntheticSource.make_encoder` hands the daemon a
:class:`SyntheticEncoder` per camera (``CameraEncoder``'s interface, ``codec`` =
``"synthetic"``) that emits one unit of pseudo-random bytes per picture, sized so that the
stream averages BITRATE bit/s: a key unit (``key_ratio`` = 3 times the others) every FPS
pictures and on request. The daemon then runs its real logic (spool, live sessions,
acknowledgements, uploads) with no vision or codec work beyond the first set's default ROI.

A unit is the 8-byte big-endian source index followed by a slice of a random buffer made
once per source (seeded), taken at an offset that moves with the index and the camera: cheap
(one copy), deterministic (same seed, camera and index, same bytes) and different for every
index.
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from typing import Any

import numpy as np

from robot_client.pipeline import EncodedUnit
from robot_client.sources import Picture, Planes, _Pacer
from shared.errors import InputError

#: The pictures' size: tiny, so that capture and the hand-off cost nothing.
WIDTH, HEIGHT = 64, 48
#: A key unit is this many times the size of the others.
KEY_RATIO = 3.0
_HEADER = 8  # the unit's source index, big-endian
_SPREAD = 1 << 16  # the random buffer is this much longer than a key unit


def parse_spec(spec: str) -> tuple[float, float | None]:
    """``"synthetic:BITRATE[:FPS]"`` -> (bit/s, frames/s or None)."""
    parts = spec.split(":")
    if parts[0] != "synthetic" or len(parts) not in (2, 3):
        raise InputError(f"a synthetic source is synthetic:BITRATE[:FPS], got {spec!r}")
    try:
        bitrate = float(parts[1])
        fps = float(parts[2]) if len(parts) == 3 else None
    except ValueError:
        raise InputError(f"synthetic:BITRATE[:FPS] takes numbers, got {spec!r}") from None
    if not (math.isfinite(bitrate) and bitrate > 0):
        raise InputError(f"the synthetic bit rate must be positive, got {parts[1]!r}")
    if fps is not None and not (math.isfinite(fps) and 0 < fps <= 1000):
        raise InputError(f"the synthetic frame rate must be in (0, 1000], got {parts[2]!r}")
    return bitrate, fps


def unit_sizes(
    bitrate: float, fps: float, gop: int, key_ratio: float = KEY_RATIO
) -> tuple[int, int]:
    """(other unit bytes, key unit bytes) of a stream averaging ``bitrate`` bit/s with one
    key unit every ``gop`` pictures: ``key = key_ratio * other`` and
    ``(key + (gop - 1) * other) / gop = bitrate / fps / 8``."""
    mean = bitrate / fps / 8.0
    other = gop * mean / (gop - 1 + key_ratio)
    return max(_HEADER + 1, round(other)), max(_HEADER + 1, round(key_ratio * other))


class SyntheticEncoder:
    """One camera's stand-in for :class:`~robot_client.pipeline.CameraEncoder`.

    Parameters
    ----------
    camera : int
        1..99; the stream is ``"camera-N"``.
    bitrate, fps : float
        The stream's mean bit rate and frame rate.
    noise : bytes
        The random buffer units are sliced from (at least a key unit long).
    gop : int, optional
        Pictures from one regular key unit to the next (default: ``round(fps)``).
    key_ratio : float
        Key unit size over the others'.
    """

    codec = "synthetic"

    def __init__(
        self,
        camera: int,
        bitrate: float,
        fps: float,
        noise: bytes,
        *,
        gop: int | None = None,
        key_ratio: float = KEY_RATIO,
    ) -> None:
        if not 1 <= camera <= 99:
            raise InputError(f"camera number {camera} is outside 1..99")
        self.camera = camera
        self.stream = f"camera-{camera}"
        self.gop = gop or max(1, round(fps))
        self.unit_bytes, self.key_bytes = unit_sizes(bitrate, fps, self.gop, key_ratio)
        if len(noise) < self.key_bytes:
            raise InputError("the random buffer is shorter than a key unit")
        self._noise = memoryview(noise)
        self._key_pending = False
        self.pictures = 0
        self.key_units = 0

    def request_key(self) -> None:
        """Make the next unit a key unit."""
        self._key_pending = True

    def encode(self, picture: Picture, roi_mask: Any = None) -> list[EncodedUnit]:
        """One unit for ``picture`` (the ROI is ignored: there is nothing to code)."""
        if picture.camera != self.camera:
            raise InputError(f"camera {picture.camera}'s picture given to {self.stream}")
        key = self.pictures % self.gop == 0 or self._key_pending
        self._key_pending = False
        self.pictures += 1
        self.key_units += int(key)
        return [
            EncodedUnit(
                self.stream, picture.index, self.unit(picture.index, key), key, picture.captured_at
            )
        ]

    def unit(self, index: int, key: bool) -> bytes:
        """The bytes of unit ``index`` (deterministic)."""
        body = (self.key_bytes if key else self.unit_bytes) - _HEADER
        room = len(self._noise) - body + 1
        offset = (index * 7919 + self.camera * 104_729) % room
        return b"".join((index.to_bytes(_HEADER, "big"), self._noise[offset : offset + body]))

    def flush(self) -> list[EncodedUnit]:
        """Nothing is held back."""
        return []


class SyntheticSource:
    """Sets of tiny identical pictures at ``fps``, and encoders of random bytes.

    Parameters
    ----------
    bitrate : float
        Mean bit/s of each camera's stream.
    fps : float
        Sets per second.
    visit_seconds : float
        ``round(visit_seconds * fps)`` sets, then ``None``.
    cameras : int
        Pictures per set.
    realtime : bool
        Pace sets at ``fps`` (as the other sources: a consumer up to 1 s behind catches up).
    seed : int
        The random buffer's seed.

    Attributes
    ----------
    gate : asyncio.Event or None
        When set to an event, the first set waits for it (a load generator starts the frame
        clock once the visit's streams are open, so no unit is captured before it can go
        out live).
    late : list of float
        Per set, seconds between its capture moment and the moment :meth:`read` handed it
        out (how far the consumer fell behind).
    """

    def __init__(
        self,
        bitrate: float,
        fps: float = 30.0,
        *,
        visit_seconds: float = 30.0,
        cameras: int = 4,
        realtime: bool = True,
        seed: int = 0,
    ) -> None:
        if not (math.isfinite(fps) and fps > 0) or visit_seconds < 0 or not 1 <= cameras <= 99:
            raise InputError("a synthetic source needs fps > 0, visit_seconds >= 0, 1-99 cameras")
        self.bitrate = float(bitrate)
        self.fps = float(fps)
        self.width, self.height = WIDTH, HEIGHT
        self.cameras = cameras
        # no calibration: the laser is never on, so nothing measures distance on these
        self.rig: dict[str, Any] = {
            "synthetic": True,
            "cameras": [
                {"name": f"camera-{c}", "image_size": [WIDTH, HEIGHT]}
                for c in range(1, cameras + 1)
            ],
        }
        self.frames = round(visit_seconds * self.fps)
        self.gate: asyncio.Event | None = None
        self.late: list[float] = []
        gop = max(1, round(self.fps))
        key_bytes = unit_sizes(self.bitrate, self.fps, gop)[1]
        self._noise = random.Random(seed).randbytes(key_bytes + _SPREAD)  # noqa: S311 (load, not keys)
        y = np.full((HEIGHT, WIDTH), 96, np.uint8)
        c = np.full((HEIGHT // 2, WIDTH // 2), 128, np.uint8)
        for plane in (y, c):
            plane.setflags(write=False)
        self._planes: Planes = (y, c, c)
        self._pacer = _Pacer(self.fps, realtime)
        self._next = 0
        self._closed = False

    def make_encoder(self, camera: int) -> SyntheticEncoder:
        """The encoder of camera ``camera`` (1-based), sharing this source's random buffer."""
        return SyntheticEncoder(camera, self.bitrate, self.fps, self._noise)

    async def read(self) -> list[Picture] | None:
        if self._closed or self._next >= self.frames:
            return None
        if self._next == 0 and self.gate is not None:
            await self.gate.wait()
        captured_at = await self._pacer.wait()
        self.late.append(max(0.0, time.time() - captured_at))
        index = self._next
        self._next += 1
        return [
            Picture(self._planes, captured_at, cam, index, False)
            for cam in range(1, self.cameras + 1)
        ]

    def stop(self) -> None:
        """End the visit early: the next :meth:`read` returns None."""
        self._closed = True

    async def aclose(self) -> None:
        self._closed = True


def open_synthetic(
    spec: str, *, visit_seconds: float = 30.0, fps: float | None = None, realtime: bool = True
) -> SyntheticSource:
    """The source ``"synthetic:BITRATE[:FPS]"`` names (FPS: the spec's, else ``fps``, else
    30)."""
    bitrate, spec_fps = parse_spec(spec)
    return SyntheticSource(
        bitrate, spec_fps or fps or 30.0, visit_seconds=visit_seconds, realtime=realtime
    )
