"""The picture planes type the lossy coders pass around: Y (H, W), Cb and Cr (H/2, W/2),
uint8 (4:2:0). :mod:`shared.codec.lossy` re-exports it, where it was first defined."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from shared.codec.errors import CodecError

Planes = list[NDArray[np.uint8]]


def check_planes(planes: Sequence[NDArray[np.generic]], width: int, height: int) -> None:
    """Refuse anything but three 4:2:0 planes of a ``width`` x ``height`` picture.

    Raises
    ------
    CodecError
        The plane count or a plane's shape is wrong (the message gives the shapes wanted).
    """
    h, w = height, width
    want = [(h, w), (h // 2, w // 2), (h // 2, w // 2)]
    if len(planes) != 3 or any(np.asarray(p).shape != s for p, s in zip(planes, want, strict=True)):
        raise CodecError(
            f"a picture is 4:2:0 planes of {w}x{h}, {w // 2}x{h // 2}, {w // 2}x{h // 2}"
        )
