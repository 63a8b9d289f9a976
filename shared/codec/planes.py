"""The picture planes type the lossy coders pass around: Y (H, W), Cb and Cr (H/2, W/2),
uint8 (4:2:0). :mod:`shared.codec.lossy` re-exports it, where it was first defined."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

Planes = list[NDArray[np.uint8]]
