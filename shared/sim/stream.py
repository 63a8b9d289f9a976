"""A synthetic camera stream: access units of a video's sizes with checkable contents.

Frame sizes follow a coded video at ``bitrate`` (key frames every ``gop`` frames, ``key_ratio``
times the size of the others, +-20 % variation); each access unit starts with a header
(magic, frame number, capture time, length, CRC-32 of the body) so a receiver can prove that
what it reassembled is exactly what was sent.
"""

from __future__ import annotations

import random
import struct
import zlib
from dataclasses import dataclass, field

_HEADER = struct.Struct("!4sIdII")
MAGIC = b"TMSY"


@dataclass(slots=True)
class SyntheticStream:
    """Parameters of the stream.

    Attributes
    ----------
    bitrate : float
        Mean bit/s.
    fps : float
        Frames per second.
    gop : int
        Frames from one key frame to the next.
    key_ratio : float
        Key-frame size over the other frames' size.
    seed : int
    """

    bitrate: float = 4e6
    fps: float = 30.0
    gop: int = 50
    key_ratio: float = 4.0
    seed: int = 1
    _rng: random.Random = field(init=False, repr=False)
    _n: int = field(init=False, repr=False)

    def __post_init__(self) -> None:
        self._rng = random.Random(self.seed)  # noqa: S311 (test data)
        self._n = 0

    def sizes(self) -> tuple[int, int]:
        """(key, other) frame sizes in bytes."""
        per_gop = self.bitrate / 8 / self.fps * self.gop
        other = per_gop / (self.gop - 1 + self.key_ratio)
        return int(other * self.key_ratio), int(other)

    def next(self, capture_time: float, key: bool | None = None) -> tuple[bytes, bool]:
        """The next access unit and whether it is a key frame (forced with ``key``)."""
        n = self._n
        self._n += 1
        is_key = n % self.gop == 0 if key is None else key or n % self.gop == 0
        key_size, other = self.sizes()
        size = max(
            _HEADER.size + 1, int((key_size if is_key else other) * self._rng.uniform(0.8, 1.2))
        )
        body = self._rng.randbytes(size - _HEADER.size)
        head = _HEADER.pack(MAGIC, n, capture_time, len(body), zlib.crc32(body))
        return head + body, is_key


def check(au: bytes) -> tuple[int, float] | None:
    """(frame number, capture time) of an intact synthetic access unit, ``None`` otherwise."""
    if len(au) < _HEADER.size:
        return None
    magic, n, t, size, crc = _HEADER.unpack_from(au)
    body = au[_HEADER.size :]
    if magic != MAGIC or size != len(body) or zlib.crc32(body) != crc:
        return None
    return n, t
