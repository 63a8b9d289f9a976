"""Opus audio (RFC 6716) through PyAV's libopus: decoding the visit's ``audio`` units.

The robot encodes (:mod:`robot_client.audio`); the file server stores the packets as they
came, and whoever plays or checks a visit's sound decodes them here.
"""

from __future__ import annotations

from typing import Any

import av
import numpy as np
from numpy.typing import NDArray

#: Opus decodes at 48 kHz whatever bandwidth was coded.
SAMPLE_RATE = 48_000


def decode_opus(packets: list[bytes]) -> NDArray[np.int16]:
    """Opus packets (in order) -> 48 kHz mono samples (for checks and the viewer).

    Raises
    ------
    ValueError
        For bytes libopus does not decode.
    """
    ctx = av.CodecContext.create("libopus", "r")
    ctx.sample_rate = SAMPLE_RATE
    ctx.layout = "mono"
    out: list[NDArray[np.int16]] = []
    for data in packets:
        try:
            frames = ctx.decode(av.Packet(data))
        except av.FFmpegError as exc:
            raise ValueError(f"not an Opus packet: {exc}") from exc
        for frame in frames:
            pcm: NDArray[Any] = frame.to_ndarray().reshape(-1)
            if pcm.dtype != np.int16:  # libopus decodes to float (fltp)
                pcm = np.clip(pcm * 32767, -32768, 32767)
            out.append(pcm.astype(np.int16))
    return np.concatenate(out) if out else np.zeros(0, np.int16)
