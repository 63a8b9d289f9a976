"""Test drivers over the media endpoints (:mod:`shared.net.media`): the ``telemed stream``
commands and the transport benchmark.

:func:`send_stream` sends a :class:`FrameSource` (the composition root, ``shared/net/cli.py``,
passes a synthetic stream) at its frame rate through a :class:`~shared.net.media.MediaSender`;
:func:`receive_stream` runs a :class:`~shared.net.media.MediaReceiver` until BYE or a
time limit. Both return the session's counts.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Any, Protocol

from shared.net.media import FrameCallback, MediaReceiver, MediaSender
from shared.net.udp import Address, free_udp_ports, widen_buffers
from shared.protocol.session import ReceiverConfig, SenderConfig

__all__ = [
    "Address",
    "FrameSource",
    "StreamPlan",
    "free_udp_ports",
    "receive_stream",
    "send_stream",
    "widen_buffers",
]


class FrameSource(Protocol):
    """What :func:`send_stream` sends: access units at ``fps`` frames per second."""

    @property
    def fps(self) -> float:
        """Frames per second."""
        ...

    def next(self, capture_time: float, key: bool | None = None) -> tuple[bytes, bool]:
        """The next access unit captured at ``capture_time`` (Unix s) and whether it is a
        key frame (``key=True`` forces one)."""
        ...


@dataclass(slots=True)
class StreamPlan:
    """What a test sender sends: ``duration`` seconds of ``stream``, then a drain.

    Attributes
    ----------
    duration : float
        Seconds of frames (``round(duration * fps)`` frames).
    stream : FrameSource
    drain : float
        Seconds to keep answering NACKs after the last frame.
    """

    duration: float
    stream: FrameSource
    drain: float = 1.0


async def send_stream(
    to: Address,
    device_key: bytes,
    plan: StreamPlan,
    config: SenderConfig | None = None,
    bind_host: str | None = None,
) -> dict[str, Any]:
    """Send ``plan.stream`` to ``to`` (RTP) / ``to+1`` (RTCP); returns the sender's counts.

    The sender answers NACKs and key-frame requests throughout, keeps answering for
    ``plan.drain`` seconds after its last frame, then sends BYE.
    """
    video = plan.stream
    async with MediaSender(to, device_key, config, bind_host=bind_host) as sender:
        start = time.time()
        for i in range(round(plan.duration * video.fps)):
            delay = start + i / video.fps - time.time()
            if delay > 0:
                await asyncio.sleep(delay)
            now = time.time()
            au, key = video.next(now, key=sender.key_frame_requested)
            sender.send(au, key, now, i)
        await sender.aclose(plan.drain)
    return sender.session.stats()


async def receive_stream(
    listen: Address,
    device_key: bytes,
    duration: float,
    config: ReceiverConfig | None = None,
    ready: asyncio.Event | None = None,
    consumer: FrameCallback | None = None,
    stop: asyncio.Event | None = None,
) -> dict[str, Any]:
    """Receive one session on ``listen`` (RTP) / ``listen+1`` (RTCP) until BYE, ``stop``
    is set, or ``duration`` seconds; returns the receiver's counts (and ``bye``).

    ``consumer`` gets the completed frames (none by default: only counted).
    """
    receiver = MediaReceiver(listen, device_key, consumer or (lambda frame: None), config)
    await receiver.start()
    waits = [asyncio.ensure_future(receiver.ended.wait())]
    if stop is not None:
        waits.append(asyncio.ensure_future(stop.wait()))
    try:
        if ready is not None:
            ready.set()
        await asyncio.wait(waits, timeout=duration, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for waiting in waits:
            waiting.cancel()
        await receiver.aclose()
    stats = receiver.session.stats()
    stats["bye"] = receiver.bye
    return stats
