"""Live views in the physician's browser: the relay's units, decoded here, sent over WebRTC.

The file server relays each camera's composite units as the robot coded them
(``GET /visits/{id}/live/camera-N``, a WebSocket over TLS verified with the hospital's CA,
the physician's bearer token; :mod:`shared.protocol.live`). A browser cannot decode the
composite ROI frame (an exact lossless ROI over a lossy layer), so this client does
(:class:`shared.codec.stream.StreamDecoder`, in a worker thread) and hands the pictures,
stamped with their capture time, to an aiortc :class:`~aiortc.RTCPeerConnection` that
answers the browser's offer: :class:`LiveBridge` is what the local viewer's
``POST /api/visits/{visit_id}/live/{camera}/offer`` calls.

Codec: the browser gets **VP8** (aiortc's libvpx encoder, realtime deadline, ``cpu-used``
-6; the bit rate follows the browser's REMB between 0.5 and 1.5 Mbit/s by default). VP8
is mandatory to implement in every WebRTC browser (RFC 7742) and does not depend on the
browser build's proprietary codecs (Chromium builds without them may lack H.264), and
aiortc's libvpx path is realtime-tuned, while its H.264 path runs libx264 at the medium
preset (``tune=zerolatency`` only) and is limited to Baseline level 3.1. ``codec="H264"``
is there for a browser that asks for it. The re-encoding happens on the physician's machine
only; the relay and the recording never re-encode.

Timing: the track always hands the encoder the newest decoded picture (a picture the
encoder had no time for is skipped, never queued), so delay does not build up. Each
picture's RTP timestamp (90 kHz) is by default the time it is handed to the encoder
(``clock="handover"``), so the browser plays pictures as they come; with
``clock="capture"`` it is the picture's capture time, and the browser's jitter buffer then
smooths the whole path's jitter (the robot's pipeline, the Wi-Fi link) by delaying every
picture: ``telemed bench viewer`` measured headless Chromium's playout at ~90-120 ms p50
after the bridge with capture timestamps, ~25 ms with hand-over timestamps, so live views
default to hand-over (the capture time stays with each picture: :class:`LivePicture`,
:attr:`RelayFeed.samples`, which keeps per picture the capture, arrival and decode times).

Nothing is written to disk: units and pictures live in memory only.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import ssl
import time
import uuid
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Literal

import av
import numpy as np
from aiortc import RTCPeerConnection, RTCRtpSender, RTCSessionDescription
from aiortc.mediastreams import MediaStreamError, MediaStreamTrack
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, InvalidStatus, WebSocketException

from physician_client.client import PhysicianClient, tls_verify
from shared.codec.stream import StreamDecoder, StreamPicture
from shared.errors import InputError, TelemedError
from shared.protocol import live

log = logging.getLogger(__name__)

#: RTP clock of video (Hz): the tracks' time base is 1/VIDEO_CLOCK.
VIDEO_CLOCK = 90_000
VIDEO_TIME_BASE = Fraction(1, VIDEO_CLOCK)
#: Largest relayed unit accepted (bytes).
MAX_UNIT_BYTES = 16 << 20
#: A viewer that lost sync asks for a key unit at most this often (seconds).
KEY_REQUEST_INTERVAL_S = 0.5
#: A feed whose connection dropped (not closed by the server) reconnects for this long.
RECONNECT_FOR_S = 60.0
#: Timing samples kept per feed.
SAMPLES = 20_000

Codec = Literal["VP8", "H264"]
#: What the pictures' RTP timestamps follow: their capture, or their hand-over here.
Clock = Literal["capture", "handover"]


class LiveRefused(TelemedError):
    """The file server refused the live view (not on the care team, not a physician, no
    such visit or stream, or the sign-in ended)."""

    status = 403
    title = "Live view refused"
    slug = "live-refused"


class LiveUnavailable(TelemedError):
    """The live view could not be opened: the file server is unreachable or the visit is
    not in progress."""

    status = 409
    title = "Live view unavailable"
    slug = "live-unavailable"


@dataclass(frozen=True)
class Sample:
    """When one picture was captured, received, decoded and handed to the encoder.

    Attributes
    ----------
    index : int
        The source frame index.
    captured_at : float
        Capture time (Unix s, the file server's clock).
    relayed_at : float
        When the relay queued it (Unix s, server clock).
    received_at : float
        When its unit arrived here (Unix s, this machine's clock).
    decoded_at : float
        When its picture was decoded (Unix s).
    """

    index: int
    captured_at: float
    relayed_at: float
    received_at: float
    decoded_at: float


@dataclass(frozen=True)
class LivePicture:
    """One decoded picture ready for a track."""

    seq: int
    index: int
    captured_at: float
    frame: av.VideoFrame
    key: bool


def to_video_frame(picture: StreamPicture) -> av.VideoFrame:
    """The 4:2:0 planes of ``picture`` as a ``yuv420p`` :class:`av.VideoFrame` (no pts)."""
    y, u, v = picture.planes
    h, w = y.shape
    stacked = np.concatenate([y.ravel(), u.ravel(), v.ravel()]).reshape(h * 3 // 2, w)
    return av.VideoFrame.from_ndarray(stacked, format="yuv420p")


def _ws_url(server_url: str, visit_id: str, stream: str) -> str:
    if server_url.startswith("https://"):
        base = "wss://" + server_url[len("https://") :]
    elif server_url.startswith("http://"):
        base = "ws://" + server_url[len("http://") :]
    else:  # pragma: no cover - the session's URL was checked at sign-in
        raise InputError(f"the file server URL {server_url!r} is not http(s)")
    return f"{base}/visits/{visit_id}/live/{stream}"


class RelayFeed:
    """One subscription to the file server's relay, decoded: the newest picture of a stream.

    Parameters
    ----------
    client : PhysicianClient
        The signed-in client (its token and CA).
    visit_id : str
    stream : str
        ``camera-1`` .. ``camera-4``.

    Attributes
    ----------
    samples : deque of Sample
        Timing of the last pictures decoded.
    counts : dict of str to int
        ``units`` received, ``skipped`` (units the relay dropped for this viewer),
        ``key_requests`` sent, ``reconnects``; the decoder's counts in :meth:`stats`.
    ended : str or None
        Why the feed ended (``None`` while it runs).
    """

    def __init__(self, client: PhysicianClient, visit_id: str, stream: str) -> None:
        self.client = client
        self.visit_id = visit_id
        self.stream = stream
        self.samples: deque[Sample] = deque(maxlen=SAMPLES)
        self.counts = {"units": 0, "skipped": 0, "key_requests": 0, "reconnects": 0}
        self.ended: str | None = None
        self._decoder = StreamDecoder()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"live-{stream}")
        self._ws: ClientConnection | None = None
        self._task: asyncio.Task[None] | None = None
        self._latest: LivePicture | None = None
        self._changed = asyncio.Event()
        self._seq = 0
        self._last_key_request = 0.0

    # --- the connection ------------------------------------------------------------------

    async def _connect(self) -> ClientConnection:
        """A subscription whose ``hello`` arrived.

        Raises
        ------
        LiveRefused
            The server refused it (close 1008 or 4404), or the token was refused twice.
        LiveUnavailable
            The visit is not in progress, or the server could not be reached.
        """
        session = self.client.session
        url = _ws_url(session.server_url, self.visit_id, self.stream)
        verify = tls_verify(session.ca_pem)
        context: ssl.SSLContext | None = None
        if url.startswith("wss://"):
            context = verify if isinstance(verify, ssl.SSLContext) else ssl.create_default_context()
        token = await self.client._fresh_token()  # the client's lock: one renewal at a time
        for attempt in (1, 2):
            try:
                ws = await connect(
                    url,
                    additional_headers={"Authorization": f"Bearer {token}"},
                    ssl=context,
                    max_size=MAX_UNIT_BYTES + live.HEADER_SIZE,
                    open_timeout=20,
                    compression=None,
                )
            except InvalidStatus as exc:  # the door refused the token: renew it once
                if attempt == 1 and exc.response.status_code in (401, 403):
                    token = await self.client._fresh_token(stale=token)
                    continue
                raise LiveRefused("the file server refused the sign-in for live views") from exc
            except (OSError, TimeoutError, WebSocketException) as exc:
                raise LiveUnavailable(f"cannot reach the file server's relay: {exc}") from exc
            try:
                first = await asyncio.wait_for(ws.recv(), timeout=20)
            except ConnectionClosed as exc:
                code = exc.rcvd.code if exc.rcvd is not None else None
                why = exc.rcvd.reason if exc.rcvd is not None else ""
                if code in (live.CLOSE_POLICY, live.CLOSE_INVALID):
                    raise LiveRefused(f"live view refused: {why or 'not allowed'}") from exc
                raise LiveUnavailable(f"the relay closed the live view ({code}: {why})") from exc
            except TimeoutError as exc:
                await ws.close()
                raise LiveUnavailable("the relay did not answer in time") from exc
            if isinstance(first, str):
                body = json.loads(first)
                if body.get("type") == "hello":
                    return ws
                if body.get("type") == "end":
                    await ws.close()
                    raise LiveUnavailable(f"the visit is not live ({body.get('reason')})")
            await ws.close()
            raise LiveUnavailable("the relay answered something unexpected")
        raise LiveRefused("the file server refused the sign-in for live views")  # not reached

    async def open(self) -> None:
        """Subscribe (raising if refused) and start receiving."""
        self._ws = await self._connect()
        self._task = asyncio.create_task(self._run(), name=f"live-feed-{self.stream}")

    async def _run(self) -> None:
        deadline: float | None = None
        backoff = 0.5
        try:
            while True:
                ws = self._ws
                assert ws is not None
                try:
                    await self._receive(ws)
                    code = ws.close_code
                except ConnectionClosed as exc:
                    code = exc.rcvd.code if exc.rcvd is not None else None
                if self.ended is not None or code in (
                    live.CLOSE_NORMAL, live.CLOSE_POLICY, live.CLOSE_INVALID,
                ):  # fmt: skip
                    self.ended = self.ended or f"closed ({code})"
                    return
                deadline = deadline or time.monotonic() + RECONNECT_FOR_S
                while True:  # dropped: reconnect (the decoder waits for a key unit)
                    if time.monotonic() > deadline:
                        self.ended = "connection lost"
                        return
                    await asyncio.sleep(backoff)
                    backoff = min(backoff * 2, 5.0)
                    try:
                        self._ws = await self._connect()
                    except LiveRefused as exc:
                        self.ended = exc.detail
                        return
                    except LiveUnavailable:
                        continue
                    self.counts["reconnects"] += 1
                    self._decoder.reset()
                    deadline, backoff = None, 0.5
                    break
        except asyncio.CancelledError:
            self.ended = self.ended or "closed"
            raise
        except Exception:
            log.exception("live feed of visit %s %s failed", self.visit_id, self.stream)
            self.ended = "failed"
        finally:
            self._changed.set()

    async def _receive(self, ws: ClientConnection) -> None:
        loop = asyncio.get_running_loop()
        async for message in ws:
            received = time.time()
            if isinstance(message, str):
                with contextlib.suppress(live.LiveFormatError):
                    body = live.parse_text(message)
                    if body["type"] == "skipped":
                        self.counts["skipped"] += int(body.get("dropped") or 0)
                    elif body["type"] == "end":
                        self.ended = str(body.get("reason") or "ended")
                continue
            try:
                unit = live.parse_unit(message)
            except live.LiveFormatError:
                continue
            self.counts["units"] += 1
            picture, lost = await loop.run_in_executor(self._pool, self._decode, unit)
            if lost:
                await self._ask_key(ws)
            if picture is None:
                continue
            decoded = time.time()
            self.samples.append(
                Sample(unit.index, unit.captured_at, unit.relayed_at, received, decoded)
            )
            self._seq += 1
            self._latest = LivePicture(self._seq, unit.index, unit.captured_at, picture,
                                       bool(unit.key))  # fmt: skip
            self._changed.set()

    def _decode(self, unit: live.LiveUnit) -> tuple[av.VideoFrame | None, bool]:
        """Decode one unit (the worker thread): the frame, and whether sync was lost."""
        picture = self._decoder.decode(unit.data, unit.key, unit.index)
        lost = self._decoder.lost_sync or (picture is None and not self._decoder.synced)
        return (None if picture is None else to_video_frame(picture)), lost

    async def _ask_key(self, ws: ClientConnection) -> None:
        now = time.monotonic()
        if now - self._last_key_request < KEY_REQUEST_INTERVAL_S:
            return
        self._last_key_request = now
        self.counts["key_requests"] += 1
        with contextlib.suppress(ConnectionClosed):
            await ws.send(live.text("key_frame"))

    # --- pictures ------------------------------------------------------------------------

    async def picture_after(self, seq: int) -> LivePicture:
        """The newest picture newer than ``seq`` (waits for one).

        Raises
        ------
        MediaStreamError
            The feed has ended.
        """
        while True:
            latest = self._latest
            if latest is not None and latest.seq > seq:
                return latest
            if self.ended is not None or (self._task is not None and self._task.done()):
                raise MediaStreamError
            self._changed.clear()
            await self._changed.wait()

    def stats(self) -> dict[str, Any]:
        """Counts of the feed and its decoder."""
        return {**self.counts, **self._decoder.counts.as_dict(), "ended": self.ended}

    async def aclose(self) -> None:
        """Unsubscribe and stop (idempotent)."""
        self.ended = self.ended or "closed"
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if self._ws is not None:
            with contextlib.suppress(Exception):
                await self._ws.close()
        self._changed.set()
        self._pool.shutdown(wait=False, cancel_futures=True)


class RelayVideoTrack(MediaStreamTrack):
    """A video track of a :class:`RelayFeed`'s newest pictures, stamped with their capture
    time (or with their hand-over to the encoder).

    Parameters
    ----------
    feed : RelayFeed
    clock : {"handover", "capture"}, optional
        ``"handover"`` (default): the RTP timestamps are the times the pictures reach the
        encoder (the browser plays them as they come); ``"capture"``: their capture times
        (the browser's jitter buffer sees the capture cadence and smooths the path's
        jitter, at the cost of delay).
    """

    kind = "video"

    def __init__(self, feed: RelayFeed, clock: Clock = "handover") -> None:
        super().__init__()
        self.feed = feed
        self.clock = clock
        self.handed: deque[tuple[int, float]] = deque(maxlen=SAMPLES)
        self._seq = 0
        self._t0: float | None = None
        self._pts = -1

    async def recv(self) -> av.VideoFrame:
        """The next picture (the newest decoded; older ones the encoder missed are skipped).

        Raises
        ------
        MediaStreamError
            The track or its feed has ended.
        """
        if self.readyState != "live":
            raise MediaStreamError
        picture = await self.feed.picture_after(self._seq)
        self._seq = picture.seq
        when = picture.captured_at if self.clock == "capture" else time.time()
        if self._t0 is None:
            self._t0 = when
        pts = round((when - self._t0) * VIDEO_CLOCK)
        self._pts = pts if pts > self._pts else self._pts + 1
        frame = picture.frame
        frame.pts = self._pts
        frame.time_base = VIDEO_TIME_BASE
        self.handed.append((picture.index, time.time()))
        return frame


class LiveBridge:
    """WebRTC answers for the local viewer: one peer connection per live camera view.

    Parameters
    ----------
    client : PhysicianClient
        The signed-in client of the hospital whose relay the views come from.
    codec : {"VP8", "H264"}, optional
        What the browser gets (see the module docstring for why VP8 is the default).
    clock : {"capture", "handover"}, optional
        What the RTP timestamps follow (:class:`RelayVideoTrack`).

    Examples
    --------
    >>> bridge = LiveBridge(client)  # doctest: +SKIP
    >>> sdp, kind = await bridge.answer(visit_id, 1, offer_sdp, "offer")  # doctest: +SKIP
    >>> await bridge.aclose()  # doctest: +SKIP
    """

    def __init__(
        self, client: PhysicianClient, *, codec: Codec = "VP8", clock: Clock = "handover"
    ) -> None:
        if codec not in ("VP8", "H264"):
            raise InputError(f"codec must be VP8 or H264, not {codec!r}")
        if clock not in ("capture", "handover"):
            raise InputError(f"clock must be capture or handover, not {clock!r}")
        self.client = client
        self.codec = codec
        self.clock = clock
        self.views: dict[RTCPeerConnection, tuple[RelayFeed, RelayVideoTrack]] = {}
        self._closed = False

    async def answer(self, visit_id: str, camera: int, sdp: str, type: str) -> tuple[str, str]:
        """Answer the browser's offer for the live view of ``camera`` of ``visit_id``.

        Parameters
        ----------
        visit_id : str
            The visit (encounter id), in progress.
        camera : int
            1..4.
        sdp : str
            The browser's offer (a ``recvonly`` video section).
        type : str
            ``"offer"``.

        Returns
        -------
        tuple of (str, str)
            The answer's SDP and type (``"answer"``), ICE candidates included (no trickle).

        Raises
        ------
        InputError
            A bad visit id, camera, type or SDP.
        LiveRefused
            The file server refused the view (not on the care team ...).
        LiveUnavailable
            The relay is unreachable or the visit is not in progress.
        """
        if self._closed:
            raise LiveUnavailable("the live bridge is closed")
        try:
            visit = str(uuid.UUID(visit_id))
        except (ValueError, TypeError) as exc:
            raise InputError(f"not a visit id: {visit_id!r}") from exc
        if not isinstance(camera, int) or not 1 <= camera <= 4:
            raise InputError(f"camera must be 1..4, not {camera!r}")
        if type != "offer":
            raise InputError(f"the browser's description must be an offer, not {type!r}")
        if not isinstance(sdp, str) or not sdp.startswith("v=0") or len(sdp) > 100_000:
            raise InputError("the offer is not an SDP session description")
        feed = RelayFeed(self.client, visit, f"camera-{camera}")
        await feed.open()
        track = RelayVideoTrack(feed, self.clock)
        pc = RTCPeerConnection()
        self.views[pc] = (feed, track)

        @pc.on("connectionstatechange")
        async def _state() -> None:
            if pc.connectionState in ("failed", "closed"):
                await self._drop(pc)

        try:
            transceiver = pc.addTransceiver(track, direction="sendonly")
            wanted = f"video/{self.codec}"
            codecs = RTCRtpSender.getCapabilities("video").codecs
            preferred = [c for c in codecs if c.mimeType == wanted]
            preferred += [c for c in codecs if c.mimeType == "video/rtx"]
            transceiver.setCodecPreferences(preferred)
            await pc.setRemoteDescription(RTCSessionDescription(sdp=sdp, type="offer"))
            if transceiver.mid is None or transceiver.stopped:
                raise InputError(f"the offer has no video section that takes {self.codec}")
            await pc.setLocalDescription(await pc.createAnswer())
        except InputError:
            await self._drop(pc)
            raise
        except Exception as exc:
            await self._drop(pc)
            raise InputError(f"the offer could not be answered: {exc}") from exc
        local = pc.localDescription
        log.info("live view of visit %s camera-%d answered (%s)", visit, camera, self.codec)
        return local.sdp, local.type

    async def _drop(self, pc: RTCPeerConnection) -> None:
        view = self.views.pop(pc, None)
        if view is not None:
            feed, track = view
            track.stop()
            await feed.aclose()
        with contextlib.suppress(Exception):
            await pc.close()

    def stats(self) -> list[dict[str, Any]]:
        """Per open view: its visit, camera and the feed's counts (no PHI)."""
        return [
            {"visit_id": feed.visit_id, "stream": feed.stream, **feed.stats()}
            for feed, _ in self.views.values()
        ]

    async def aclose(self) -> None:
        """Close every view (idempotent)."""
        self._closed = True
        for pc in list(self.views):
            await self._drop(pc)
