"""Visits being ingested: their media sessions, the units they deliver, the acknowledgements.

One visit holds up to five streams (four cameras, audio) with a UDP port pair each, taken
from a block of the server's range reserved when the visit opens (so a relay or NAT in front
of one robot maps one contiguous block). Units come live from the sessions
(:class:`shared.net.media.MediaReceiver`) or from the robot's spool (HTTP upload); both go
through :class:`~file_server.recorder.Recorder`, which stores each unit once.
"""

from __future__ import annotations

import logging
import os
import time
import uuid
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from file_server.config import FileServerSettings
from file_server.recorder import Recorder, StreamBuffer, Unit, utc
from shared.db import MediaKind
from shared.net.media import MediaReceiver, ReceivedFrame
from shared.protocol import control as msg
from shared.protocol.session import ReceiverConfig

if TYPE_CHECKING:
    from file_server.relay import Relay

log = logging.getLogger(__name__)

#: Port pairs per visit: four cameras and the audio.
PAIRS_PER_VISIT = 5
CAMERA_STREAMS = ("camera-1", "camera-2", "camera-3", "camera-4")
Notify = Callable[[msg._Message], Awaitable[None]]


class IngestRefused(Exception):
    """A visit or stream the server cannot take now; ``code`` goes to the robot."""

    def __init__(self, code: str, detail: str) -> None:
        super().__init__(detail)
        self.code = code
        self.detail = detail


def parse_announce(text: str) -> tuple[str, int, int]:
    """``HOST:FIRST-LAST`` -> (host, first, last)."""
    host, sep, ports = text.rpartition(":")
    first, dash, last = ports.partition("-")
    if not sep or not host or not dash or not first.isdigit() or not last.isdigit():
        raise ValueError(f"media announce must be HOST:FIRST-LAST, got {text!r}")
    return host.strip("[]"), int(first), int(last)


@dataclass
class VisitState:
    """One visit being ingested."""

    visit_id: uuid.UUID
    robot_id: uuid.UUID
    patient_id: uuid.UUID
    device_key: bytes
    block: int | None = None  # the port block, held while the visit streams
    notify: Notify | None = None
    clock_offset: float = 0.0  # robot clock minus server clock, seconds
    receivers: dict[str, MediaReceiver] = field(default_factory=dict)
    buffers: dict[str, StreamBuffer] = field(default_factory=dict)
    refused: str | None = None


class Ingest:
    """The visits the server is ingesting, their sessions and their storage.

    Parameters
    ----------
    settings : FileServerSettings
    recorder : Recorder
    """

    def __init__(self, settings: FileServerSettings, recorder: Recorder) -> None:
        self.settings = settings
        self.recorder = recorder
        self.visits: dict[uuid.UUID, VisitState] = {}
        first, last = settings.media_first_port, settings.media_last_port
        first += first % 2
        self._first = first
        self._blocks = max(0, (last - first + 1) // (2 * PAIRS_PER_VISIT))
        if self._blocks < 1:
            raise ValueError("the media port range holds no visit (5 port pairs each)")
        self._free = list(range(min(self._blocks, settings.max_visits)))
        if settings.media_announce:
            host, a_first, a_last = parse_announce(settings.media_announce)
            if a_last - a_first != last - settings.media_first_port:
                raise ValueError("--media-announce must name a range as long as the bound one")
            self._announce: tuple[str, int] = (host, a_first - settings.media_first_port + first)
        else:
            self._announce = (settings.media_host, first)
        self.counts: dict[str, int] = {"frames_live": 0, "frames_late": 0, "frames_uploaded": 0}
        recorder.on_stored = self._stored
        recorder.on_refused = self._refused
        #: The live relay (:mod:`file_server.relay`): sees each live unit after the recorder.
        self.relay: Relay | None = None

    # --- visits ------------------------------------------------------------------------

    def attach(
        self,
        visit_id: uuid.UUID,
        robot_id: uuid.UUID,
        patient_id: uuid.UUID,
        device_key: bytes,
        notify: Notify | None,
    ) -> VisitState:
        """Start (or resume) ingesting a visit; a resumed visit keeps its port block."""
        state = self.visits.get(visit_id)
        if state is not None:
            if state.robot_id != robot_id:
                raise IngestRefused("forbidden", "this visit belongs to another robot")
            state.notify = notify
            state.device_key = device_key
            return state
        state = VisitState(visit_id, robot_id, patient_id, device_key, None, notify)
        self.visits[visit_id] = state
        return state

    def _block(self, state: VisitState) -> int:
        """The visit's port block, taken when its first stream opens."""
        if state.block is None:
            if not self._free:
                raise IngestRefused("busy", "the server ingests as many visits as it may")
            state.block = self._free.pop(0)
        return state.block

    async def open_stream(
        self, state: VisitState, request: msg.OpenStream
    ) -> tuple[str, int, bytes]:
        """A fresh session for one stream: returns the announced host and port, and the salt."""
        if state.refused:
            raise IngestRefused(state.refused, "the server cannot store more of this visit")
        slot = _slot(request.stream)
        port = self._first + 2 * (self._block(state) * PAIRS_PER_VISIT + slot)
        old = state.receivers.pop(request.stream, None)
        if old is not None:
            await old.aclose()
        kind = MediaKind.audio if request.stream == "audio" else MediaKind.video
        buf = await self.recorder.stream(state.visit_id, request.stream, kind, request.codec)
        state.buffers[request.stream] = buf
        salt = os.urandom(8)
        deadline = self.settings.deadline_ms / 1000
        config = (
            ReceiverConfig.audio(deadline=deadline)  # Opus, RFC 7587
            if kind is MediaKind.audio
            else ReceiverConfig(deadline=deadline)
        )
        receiver = MediaReceiver(
            (self.settings.media_host, port),
            state.device_key,
            lambda frame: self._live(state, buf, frame),
            config,
            salt=salt,
            first_index=request.first_index,
        )
        try:
            await receiver.start()
        except OSError as exc:
            log.error("media port %d unavailable: %s", port, exc.strerror)
            raise IngestRefused("busy", "the server's media port for this stream is taken") from exc
        state.receivers[request.stream] = receiver
        return self._announce[0], self._announce[1] + (port - self._first), salt

    async def end_stream(self, state: VisitState, stream: str) -> None:
        """The robot sends no more live units of ``stream``: seal what is buffered."""
        receiver = state.receivers.pop(stream, None)
        if receiver is not None:
            await receiver.aclose()
        if self.relay is not None:
            self.relay.end(state.visit_id, stream)
        buf = state.buffers.get(stream)
        if buf is not None:
            await self.recorder.flush(buf)

    async def release(self, state: VisitState) -> None:
        """The visit streams no more (its end): sessions closed, buffers sealed, the port
        block freed; uploads from the robot's spool are still taken."""
        for stream in list(state.receivers):
            await self.end_stream(state, stream)
        for buf in state.buffers.values():
            await self.recorder.flush(buf)
        if state.block is not None:
            self._free.append(state.block)
            self._free.sort()
            state.block = None

    async def detach(self, visit_id: uuid.UUID) -> None:
        """Stop ingesting a visit (its robot went away, or the server stops); a robot that
        comes back resumes it with ``open_visit``."""
        state = self.visits.pop(visit_id, None)
        if state is not None:
            await self.release(state)

    async def aclose(self) -> None:
        for visit_id in list(self.visits):
            await self.detach(visit_id)

    async def push(self, visit_id: uuid.UUID, request: msg.Request) -> bool:
        """Send a request to the visit's robot over its control channel; False when the
        robot is not connected for this visit. A key-frame request also goes out as an RTCP
        PLI on the stream's session (it is there at once, even when the channel is slow)."""
        if request.what == "key_frame":
            for stream in [request.stream] if request.stream else list(CAMERA_STREAMS):
                self.request_key_frame(visit_id, stream)
        state = self.visits.get(visit_id)
        if state is None or state.notify is None:
            return False
        try:
            await state.notify(request)
        except Exception:
            return False
        return True

    def request_key_frame(self, visit_id: uuid.UUID, stream: str) -> bool:
        state = self.visits.get(visit_id)
        receiver = state.receivers.get(stream) if state else None
        if receiver is None:
            return False
        receiver.request_key_frame()
        return True

    # --- units -------------------------------------------------------------------------

    def _live(self, state: VisitState, buf: StreamBuffer, frame: ReceivedFrame) -> None:
        robot_time = frame.capture_time if frame.capture_time is not None else None
        captured = robot_time - state.clock_offset if robot_time is not None else time.time()
        unit = Unit(
            frame.index, frame.data, frame.key, utc(captured), frame.rtp_timestamp, frame.on_time
        )
        self.counts["frames_live" if frame.on_time else "frames_late"] += 1
        self.recorder.add(buf, unit)
        if self.relay is not None:
            self.relay.offer(state.visit_id, buf.stream, unit)

    async def upload(
        self, state: VisitState, stream: str, units: list[tuple[int, bytes, bool, float]]
    ) -> dict[str, Any]:
        """Units from the robot's spool (index, data, key, robot capture time): stored once,
        durable when this returns."""
        if state.refused:
            raise IngestRefused(state.refused, "the server cannot store more of this visit")
        buf = state.buffers.get(stream)
        if buf is None:
            kind = MediaKind.audio if stream == "audio" else MediaKind.video
            codec = "opus" if kind is MediaKind.audio else "composite"
            buf = await self.recorder.stream(state.visit_id, stream, kind, codec)
            state.buffers[stream] = buf
        verdicts: dict[str, list[int]] = {"new": [], "duplicate": [], "conflict": [], "refused": []}
        for index, data, key, robot_time in units:
            unit = Unit(index, data, key, utc(robot_time - state.clock_offset), None, False)
            verdicts[self.recorder.add(buf, unit)].append(index)
        await self.recorder.flush(buf)
        if state.refused:
            raise IngestRefused(state.refused, "the server could not store these units")
        self.counts["frames_uploaded"] += len(verdicts["new"])
        stored = [i for i in verdicts["new"] + verdicts["duplicate"] if i in buf.stored]
        return {
            "stored": msg.ranges(stored),
            "duplicates": len(verdicts["duplicate"]),
            "conflicts": verdicts["conflict"],
            "refused": verdicts["refused"],
        }

    async def _stored(self, visit_id: uuid.UUID, stream: str, indices: list[int]) -> None:
        state = self.visits.get(visit_id)
        if state is None or state.notify is None or not indices:
            return
        try:
            await state.notify(msg.Stored(visit_id=str(visit_id), stream=stream,
                                          ranges=msg.ranges(indices)))  # fmt: skip
        except Exception:  # the robot went away: it asks again after reconnecting
            log.info("acknowledgement not delivered (robot disconnected)")

    async def _refused(self, visit_id: uuid.UUID, reason: str) -> None:
        state = self.visits.get(visit_id)
        if state is None:
            return
        state.refused = reason
        log.warning("visit %s: units refused (%s)", visit_id, reason)
        if state.notify is not None:
            try:
                await state.notify(
                    msg.Error(code=reason, detail="the server cannot store more of this visit")
                )
            except Exception:
                log.info("refusal not delivered (robot disconnected)")

    def stats(self) -> dict[str, Any]:
        sessions = [r.stats() for v in self.visits.values() for r in v.receivers.values()]
        return {
            **self.counts,
            **self.recorder.counts,
            "visits": len(self.visits),
            "sessions": len(sessions),
            "frames_lost": sum(int(s.get("frames_lost", 0)) for s in sessions),
            "packets_repaired": sum(
                int(s.get("packets_recovered_fec", 0)) + int(s.get("packets_recovered_rtx", 0))
                for s in sessions
            ),
        }


def _slot(stream: str) -> int:
    if stream == "audio":
        return 4
    if stream.startswith("camera-"):
        return int(stream.split("-")[1]) - 1
    raise IngestRefused("invalid", f"stream {stream!r} has no media session")
