"""The duplex: the physician's camera and microphone to the bedside robot.

The viewer's page asks the browser for the camera and microphone (``getUserMedia``) and
offers them over WebRTC to this client (``POST /api/visits/{id}/duplex/offer`` of the local
viewer; ``static/duplex.js``). :class:`DuplexBridge` answers with aiortc, which decodes the
browser's VP8/Opus here; each call then

- **re-encodes** the pictures with libx264 (:class:`shared.codec.x264.X264Encoder`:
  Annex B, in-band SPS/PPS on key pictures, ``veryfast`` / ``zerolatency``, VBV-capped at
  :data:`BITRATE`, a key picture every 2 s or when the robot asks), scaled to fit 640x360
  (aspect kept), at most 15 pictures a second (later ones skipped by their arrival time);
  and the sound with Opus (20 ms packets, 48 kHz mono, 32 kbit/s: libopus through PyAV).
  H.264 and Opus are what the project already decodes everywhere (the robot's FFmpeg), and
  the small size keeps the hospital Wi-Fi's downlink load at ~0.6 Mbit/s;
- **sends** the units upstream over a TLS WebSocket (``wss://SERVER/visits/{id}/duplex``,
  the physician's bearer token; :mod:`shared.protocol.duplex`), which the file server
  forwards to the robot's own WebSocket (:mod:`file_server.duplex` says why not SRTP). The
  queue to the server is bounded (:data:`QUEUE`): on a slow uplink the newest units are
  dropped and the next picture is a key picture, so delay does not build up.

The server answers ``hello`` once the robot has opened its end; a refusal (not on the care
team, another physician talking, the visit not live, the robot not connected) fails the
offer with :class:`DuplexRefused` (403) or :class:`DuplexUnavailable` (409) before any
media flows. Nothing is written to disk here.
"""

from __future__ import annotations

import asyncio
import contextlib
import fractions
import json
import logging
import ssl
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import av
import numpy as np
from aiortc import RTCPeerConnection, RTCSessionDescription
from aiortc.mediastreams import MediaStreamError, MediaStreamTrack
from numpy.typing import NDArray
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException

from physician_client.client import PhysicianClient, tls_verify
from physician_client.live import checked_offer
from shared.codec.x264 import X264Encoder, frame_to_planes
from shared.errors import InputError, TelemedError
from shared.protocol import duplex, live

log = logging.getLogger(__name__)

#: The largest picture sent (width, height); a camera's aspect is kept inside it.
MAX_SIZE = (640, 360)
#: Pictures a second at most.
FPS = 15.0
#: The H.264 layer's cap, bit/s.
BITRATE = 600_000
#: Messages queued to the server at most before new ones are dropped.
QUEUE = 64
SAMPLE_RATE = 48_000
CHUNK = 960  # 20 ms
OPUS_BITRATE = 32_000
#: Closes that mean "refused" (the live relay's, and another physician talking).
REFUSALS = (live.CLOSE_POLICY, live.CLOSE_INVALID, 4401, 4409)


class DuplexRefused(TelemedError):
    """The file server refused the call (not on the care team, another physician talking,
    the sign-in ended)."""

    status = 403
    title = "Call refused"
    slug = "duplex-refused"


class DuplexUnavailable(TelemedError):
    """The call could not be opened: the server is unreachable, the visit is not live, or
    its robot is not connected."""

    status = 409
    title = "Call unavailable"
    slug = "duplex-unavailable"


def fit(width: int, height: int, box: tuple[int, int] = MAX_SIZE) -> tuple[int, int]:
    """The even size of a ``width`` x ``height`` picture scaled (down only) into ``box``."""
    scale = min(box[0] / width, box[1] / height, 1.0)
    return max(2, round(width * scale / 2) * 2), max(2, round(height * scale / 2) * 2)


def _ws_url(server_url: str, visit_id: str) -> str:
    base = server_url.replace("https://", "wss://", 1).replace("http://", "ws://", 1)
    return f"{base.rstrip('/')}/visits/{visit_id}/duplex"


class Uplink:
    """The WebSocket to the file server's end of a call: a bounded queue of messages.

    Attributes
    ----------
    counts : dict of str to int
        ``video`` / ``audio`` messages sent, ``dropped`` (queue full), ``key_requests``
        (from the robot).
    ended : str or None
        Why the call ended (``None`` while it runs).
    """

    def __init__(self, client: PhysicianClient, visit_id: str) -> None:
        self.client = client
        self.visit_id = visit_id
        self.counts = {"video": 0, "audio": 0, "dropped": 0, "key_requests": 0}
        self.ended: str | None = None
        self.key_wanted = False
        self.done = asyncio.Event()
        self._queue: asyncio.Queue[bytes] = asyncio.Queue(QUEUE)
        self._ws: ClientConnection | None = None
        self._tasks: list[asyncio.Task[None]] = []

    async def open(self) -> None:
        """Connect and wait until the robot has joined (``hello``).

        Raises
        ------
        DuplexRefused, DuplexUnavailable
        """
        session = self.client.session
        url = _ws_url(session.server_url, self.visit_id)
        context: ssl.SSLContext | None = None
        if url.startswith("wss://"):
            verify = tls_verify(session.ca_pem)
            context = verify if isinstance(verify, ssl.SSLContext) else ssl.create_default_context()
        token = await self.client._fresh_token()
        for attempt in (1, 2):
            try:
                ws = await connect(url, additional_headers={"Authorization": f"Bearer {token}"},
                                   ssl=context, open_timeout=20, compression=None)  # fmt: skip
            except InvalidStatus as exc:
                if attempt == 1 and exc.response.status_code in (401, 403):
                    token = await self.client._fresh_token(stale=token)
                    continue
                raise DuplexRefused("the file server refused the sign-in for the call") from exc
            except (OSError, TimeoutError, WebSocketException) as exc:
                raise DuplexUnavailable(f"cannot reach the file server: {exc}") from exc
            break
        else:  # pragma: no cover - the loop returns or raises
            raise DuplexRefused("the file server refused the sign-in for the call")
        try:
            first = await asyncio.wait_for(ws.recv(), 45)  # the robot joins within 20 s
        except ConnectionClosed as exc:
            code = exc.rcvd.code if exc.rcvd is not None else None
            why = exc.rcvd.reason if exc.rcvd is not None else ""
            if code in REFUSALS:
                raise DuplexRefused(f"call refused: {why or 'not allowed'}") from exc
            raise DuplexUnavailable(f"the server closed the call ({code}: {why})") from exc
        except TimeoutError as exc:
            await ws.close()
            raise DuplexUnavailable("the server did not answer in time") from exc
        body = json.loads(first) if isinstance(first, str) else {}
        if body.get("type") != "hello":
            await ws.close()
            raise DuplexUnavailable(f"the call did not open ({body.get('reason', '?')})")
        self._ws = ws
        self._tasks = [asyncio.create_task(self._send(ws), name="duplex-send"),
                       asyncio.create_task(self._read(ws), name="duplex-read")]  # fmt: skip

    def put(self, unit: duplex.DuplexUnit) -> None:
        """Queue one unit (never blocks: a full queue drops it, and video asks itself for
        a key picture next)."""
        if self.ended is not None:
            return
        try:
            self._queue.put_nowait(duplex.pack(unit))
        except asyncio.QueueFull:
            self.counts["dropped"] += 1
            if unit.kind == "video":
                self.key_wanted = True
            return
        self.counts[unit.kind] += 1

    async def _send(self, ws: ClientConnection) -> None:
        try:
            while True:
                message = await self._queue.get()
                await ws.send(message)
                self._queue.task_done()
        except ConnectionClosed:
            self._end("closed")

    async def _read(self, ws: ClientConnection) -> None:
        try:
            async for message in ws:
                if not isinstance(message, str):
                    continue
                with contextlib.suppress(live.LiveFormatError):
                    body = live.parse_text(message)
                    if body["type"] == "key_frame":
                        self.counts["key_requests"] += 1
                        self.key_wanted = True
                    elif body["type"] == "end":
                        self._end(str(body.get("reason") or "ended"))
            self._end(f"closed ({ws.close_code})")
        except ConnectionClosed as exc:
            self._end(f"closed ({exc.rcvd.code if exc.rcvd else None})")

    def _end(self, reason: str) -> None:
        if self.ended is None:
            self.ended = reason
        self.done.set()

    async def aclose(self, drain_s: float = 1.0) -> None:
        """Send what is queued (for up to ``drain_s``), then close (idempotent)."""
        if self._ws is not None and self.ended is None:
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(self._queue.join(), drain_s)
        self._end(self.ended or "hung up")
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if self._ws is not None:
            with contextlib.suppress(Exception):
                await self._ws.close()


class VideoCoder:
    """Decoded browser pictures -> H.264 units (at most :data:`FPS` a second)."""

    def __init__(self, uplink: Uplink, pool: ThreadPoolExecutor) -> None:
        self.uplink = uplink
        self.pool = pool
        self.encoder: X264Encoder | None = None
        self.index = 0
        self._due = 0.0

    def _encode(self, frame: av.VideoFrame, key: bool) -> tuple[bytes, bool]:
        if self.encoder is None:
            w, h = fit(frame.width, frame.height)
            self.encoder = X264Encoder(w, h, FPS, bitrate=BITRATE, preset="veryfast",
                                       gop=round(2 * FPS), threads=1)  # fmt: skip
        enc = self.encoder
        scaled = frame.reformat(width=enc.width, height=enc.height, format="yuv420p")
        return enc.encode_planes(frame_to_planes(scaled), key=key)

    async def run(self, track: MediaStreamTrack) -> None:
        loop = asyncio.get_running_loop()
        period = 1.0 / FPS
        while self.uplink.ended is None:
            try:
                frame = await track.recv()
            except MediaStreamError:
                return
            now = time.time()
            if now < self._due - period / 4:  # (a quarter period's slack for the jitter)
                continue  # over the rate: skipped
            self._due = self._due + period if now - self._due < period else now + period
            key, self.uplink.key_wanted = self.uplink.key_wanted, False
            assert isinstance(frame, av.VideoFrame)
            data, is_key = await loop.run_in_executor(self.pool, self._encode, frame, key)
            if not data:
                continue
            self.uplink.put(duplex.DuplexUnit("video", self.index, is_key, now, data))
            self.index += 1


class AudioCoder:
    """Decoded browser sound -> Opus packets of 20 ms (48 kHz mono)."""

    def __init__(self, uplink: Uplink) -> None:
        self.uplink = uplink
        ctx = av.CodecContext.create("libopus", "w")
        ctx.sample_rate = SAMPLE_RATE
        ctx.layout = "mono"
        ctx.format = "s16"
        ctx.bit_rate = OPUS_BITRATE
        ctx.time_base = fractions.Fraction(1, SAMPLE_RATE)
        ctx.open()
        self._ctx = ctx
        self._resampler = av.AudioResampler(format="s16", layout="mono", rate=SAMPLE_RATE)
        self._buffer: NDArray[np.int16] = np.zeros(0, np.int16)
        self._t0: float | None = None
        self._chunks = 0
        self.index = 0

    def add(self, frame: av.AudioFrame) -> None:
        if self._t0 is None:
            self._t0 = time.time() - frame.samples / (frame.sample_rate or SAMPLE_RATE)
        frame.pts = None
        for out in self._resampler.resample(frame):
            pcm = np.asarray(out.to_ndarray(), np.int16).reshape(-1)
            self._buffer = np.concatenate([self._buffer, pcm])
        while len(self._buffer) >= CHUNK:
            chunk, self._buffer = self._buffer[:CHUNK], self._buffer[CHUNK:]
            samples = av.AudioFrame.from_ndarray(chunk.reshape(1, -1), format="s16",
                                                 layout="mono")  # fmt: skip
            samples.sample_rate = SAMPLE_RATE
            samples.pts = self._chunks * CHUNK
            self._chunks += 1
            for packet in self._ctx.encode(samples):
                at = self._t0 + self.index * CHUNK / SAMPLE_RATE
                self.uplink.put(duplex.DuplexUnit("audio", self.index, True, at, bytes(packet)))
                self.index += 1

    async def run(self, track: MediaStreamTrack) -> None:
        while self.uplink.ended is None:
            try:
                frame = await track.recv()
            except MediaStreamError:
                return
            assert isinstance(frame, av.AudioFrame)
            self.add(frame)


@dataclass
class Call:
    """One call: its peer connection, the uplink, the coders' tasks."""

    visit_id: str
    pc: RTCPeerConnection
    uplink: Uplink
    video: VideoCoder
    audio: AudioCoder
    tasks: list[asyncio.Task[None]] = field(default_factory=list)

    def stats(self) -> dict[str, Any]:
        return {"visit_id": self.visit_id, **self.uplink.counts, "ended": self.uplink.ended,
                "pictures": self.video.index, "audio_packets": self.audio.index}  # fmt: skip


class DuplexBridge:
    """WebRTC answers for the page's camera and microphone: one call per visit.

    Parameters
    ----------
    client : PhysicianClient
        The signed-in client of the visit's hospital.
    """

    def __init__(self, client: PhysicianClient) -> None:
        self.client = client
        self.calls: dict[str, Call] = {}
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="duplex-x264")
        self._closed = False

    async def answer(self, visit_id: str, sdp: str, type: str) -> tuple[str, str]:
        """Answer the browser's offer (its camera and/or microphone, ``sendonly``) for a
        call to the bedside of ``visit_id``.

        Returns
        -------
        tuple of (str, str)
            The answer's SDP and type, ICE candidates included (no trickle).

        Raises
        ------
        InputError
            A bad visit id, type or SDP, or an offer with no audio or video to receive.
        DuplexRefused, DuplexUnavailable
            As the file server decided (see the module).
        """
        if self._closed:
            raise DuplexUnavailable("the duplex bridge is closed")
        visit = checked_offer(visit_id, sdp, type)
        await self.hangup(visit)  # a new offer replaces this page's earlier call
        uplink = Uplink(self.client, visit)
        await uplink.open()
        pc = RTCPeerConnection()
        call = Call(visit, pc, uplink, VideoCoder(uplink, self._pool), AudioCoder(uplink))
        self.calls[visit] = call

        @pc.on("track")
        def _track(track: MediaStreamTrack) -> None:
            coder = call.video if track.kind == "video" else call.audio
            call.tasks.append(asyncio.create_task(coder.run(track), name=f"duplex-{track.kind}"))

        @pc.on("connectionstatechange")
        async def _state() -> None:
            if pc.connectionState in ("failed", "closed"):
                await self.hangup(visit)

        async def _watch() -> None:  # the server ended the call: close the browser's side
            await uplink.done.wait()
            log.info("duplex call of visit %s ended: %s", visit, uplink.ended)
            if self.calls.get(visit) is call:
                await self.hangup(visit)

        call.tasks.append(asyncio.create_task(_watch(), name="duplex-watch"))
        try:
            await pc.setRemoteDescription(RTCSessionDescription(sdp=sdp, type="offer"))
            if not any(t.receiver is not None and t.direction in ("recvonly", "sendrecv")
                       for t in pc.getTransceivers()):  # fmt: skip
                raise InputError("the offer sends neither audio nor video")
            await pc.setLocalDescription(await pc.createAnswer())
        except InputError:
            await self.hangup(visit)
            raise
        except Exception as exc:
            await self.hangup(visit)
            raise InputError(f"the offer could not be answered: {exc}") from exc
        local = pc.localDescription
        log.info("duplex call of visit %s answered", visit)
        return local.sdp, local.type

    async def hangup(self, visit_id: str) -> bool:
        """End the call to ``visit_id`` (what was coded is sent first); whether one was open."""
        call = self.calls.pop(visit_id, None)
        if call is None:
            return False
        await call.uplink.aclose()
        current = asyncio.current_task()
        for task in call.tasks:
            if task is not current:
                task.cancel()
        for task in call.tasks:
            if task is not current:
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
        with contextlib.suppress(Exception):
            await call.pc.close()
        log.info("duplex call of visit %s closed: %s", visit_id, call.stats())
        return True

    def stats(self) -> list[dict[str, Any]]:
        """Per open call: counts only (no PHI)."""
        return [call.stats() for call in self.calls.values()]

    async def aclose(self) -> None:
        """Hang up every call (idempotent)."""
        self._closed = True
        for visit in list(self.calls):
            await self.hangup(visit)
        self._pool.shutdown(wait=False, cancel_futures=True)
