"""Live views in the physician's browser: the relay's units, decoded here, sent over WebRTC.

The file server relays each camera's composite units as the robot coded them
(``GET /visits/{id}/live/camera-N``, a WebSocket over TLS verified with the hospital's CA,
the physician's bearer token; :mod:`shared.protocol.live`). A browser cannot decode the
composite ROI frame (an exact lossless ROI over a lossy layer), so this client does
(:class:`shared.codec.stream.StreamDecoder`, in a worker thread) and hands the pictures,
stamped with their capture time, to an aiortc :class:`~aiortc.RTCPeerConnection` that
answers the browser's offer: :class:`LiveBridge` is what the local viewer's
``POST /api/visits/{visit_id}/live/offer`` calls (:meth:`LiveBridge.answer_visit`: the four
cameras and the audio) and ``POST /api/visits/{visit_id}/live/{camera}/offer``
(:meth:`LiveBridge.answer`: one camera, as ``telemed bench viewer`` measures it).

One peer connection per visit, not one per camera: the browser offers four ``recvonly``
video sections and one ``recvonly`` audio section, and the bridge answers each with a track
(``camera-1`` .. ``camera-4`` in the offer's order, then ``audio``; the answer says which
``mid`` carries which stream). One connection is one ICE and DTLS handshake instead of four,
the browser's bandwidth estimate (REMB) covers the whole downlink, and the visit's sound and
pictures open and close together. Each stream still has its own relay subscription
(:class:`RelayFeed`), its own decoder thread and its own VP8 encoder. (No lip sync is
attempted: the pictures are stamped at hand-over, the sound at its capture cadence.)

Audio: the relay forwards the robot's ``audio`` stream (Opus packets of 20 ms, RFC 7587, as
the robot's :class:`~robot_client.audio.OpusEncoder` coded them) like the cameras' units;
the bridge passes them to the browser **unchanged** (:class:`RelayAudioTrack` hands aiortc
:class:`av.Packet` objects, which its sender packetises without re-encoding): Opus is the
mandatory WebRTC audio codec (RFC 7874), a mono packet is valid in the ``opus/48000/2``
payload the browser negotiates (RFC 7587: the ``2`` is no promise of stereo), and passing
them through saves a decode and an encode per 20 ms and keeps the robot's coding. The RTP
timestamps follow the units' indices (unit ``k`` is the sound captured ``k * 20`` ms after
the first), so the browser's jitter buffer plays them at the capture cadence and conceals
the units the relay dropped.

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
from aiortc import (
    RTCPeerConnection,
    RTCRtpSender,
    RTCRtpTransceiver,
    RTCSessionDescription,
)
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
#: The cameras of a visit's live view, and its sound.
CAMERAS = ("camera-1", "camera-2", "camera-3", "camera-4")
AUDIO = "audio"
#: Opus: the RTP clock (Hz) and samples per relayed unit (20 ms).
AUDIO_CLOCK = 48_000
AUDIO_TIME_BASE = Fraction(1, AUDIO_CLOCK)
AUDIO_UNIT_SAMPLES = 960
#: Audio units queued for the sender at most (1 s); older ones are dropped.
AUDIO_QUEUE = 50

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
            await self._on_unit(ws, unit, received)

    async def _on_unit(self, ws: ClientConnection, unit: live.LiveUnit, received: float) -> None:
        """One relayed unit: decoded (the worker thread), the newest picture kept."""
        loop = asyncio.get_running_loop()
        picture, lost = await loop.run_in_executor(self._pool, self._decode, unit)
        if lost:
            await self._ask_key(ws)
        if picture is None:
            return
        decoded = time.time()
        self.samples.append(
            Sample(unit.index, unit.captured_at, unit.relayed_at, received, decoded)
        )
        self._seq += 1
        self._latest = LivePicture(self._seq, unit.index, unit.captured_at, picture, bool(unit.key))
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


class AudioFeed(RelayFeed):
    """The relay's ``audio`` stream of a visit: its Opus units as they come, not decoded.

    Units queue (at most :data:`AUDIO_QUEUE`, the oldest dropped first) until the track
    takes them; every Opus packet is a decoder entry point, so no key unit is ever asked for.
    """

    def __init__(self, client: PhysicianClient, visit_id: str) -> None:
        super().__init__(client, visit_id, AUDIO)
        self._units: deque[live.LiveUnit] = deque(maxlen=AUDIO_QUEUE)
        self.counts["audio_dropped"] = 0

    async def _on_unit(self, ws: ClientConnection, unit: live.LiveUnit, received: float) -> None:
        if not unit.data:
            return
        if len(self._units) == self._units.maxlen:
            self.counts["audio_dropped"] += 1
        self._units.append(unit)
        self.samples.append(Sample(unit.index, unit.captured_at, unit.relayed_at, received,
                                   received))  # fmt: skip
        self._changed.set()

    async def unit_next(self) -> live.LiveUnit:
        """The oldest unit not yet taken (waits for one).

        Raises
        ------
        MediaStreamError
            The feed has ended.
        """
        while True:
            if self._units:
                return self._units.popleft()
            if self.ended is not None or (self._task is not None and self._task.done()):
                raise MediaStreamError
            self._changed.clear()
            await self._changed.wait()

    def stats(self) -> dict[str, Any]:
        return {**self.counts, "ended": self.ended}


class RelayAudioTrack(MediaStreamTrack):
    """An audio track of an :class:`AudioFeed`'s Opus units, passed through unchanged.

    :meth:`recv` returns :class:`av.Packet` objects (aiortc's sender packetises those
    without coding them again), stamped at 48 kHz from the units' indices: unit ``k`` after
    the first one the track saw is ``k * 960`` samples later.
    """

    kind = "audio"

    def __init__(self, feed: AudioFeed) -> None:
        super().__init__()
        self.feed = feed
        self.sent = 0
        self._first: int | None = None
        self._pts = -1

    async def recv(self) -> av.Packet[Any]:
        """The next Opus packet.

        Raises
        ------
        MediaStreamError
            The track or its feed has ended.
        """
        if self.readyState != "live":
            raise MediaStreamError
        unit = await self.feed.unit_next()
        if self._first is None:
            self._first = unit.index
        pts = (unit.index - self._first) * AUDIO_UNIT_SAMPLES
        self._pts = pts if pts > self._pts else self._pts + AUDIO_UNIT_SAMPLES
        packet = av.Packet(unit.data)
        packet.pts = self._pts
        packet.time_base = AUDIO_TIME_BASE
        self.sent += 1
        return packet


@dataclass
class VisitView:
    """One peer connection carrying a visit's four cameras and its audio.

    Attributes
    ----------
    visit_id : str
    feeds : dict of str to RelayFeed
        Per stream (``camera-1`` .. ``camera-4``, ``audio``) its relay subscription.
    tracks : dict of str to MediaStreamTrack
        Per stream the track sent to the browser.
    mids : dict of str to str
        The answer's ``mid`` of each stream sent.
    """

    visit_id: str
    feeds: dict[str, RelayFeed]
    tracks: dict[str, MediaStreamTrack]
    mids: dict[str, str]


@dataclass(frozen=True)
class LiveAnswer:
    """The answer to a visit's offer: the SDP, its type and which ``mid`` is which stream."""

    sdp: str
    type: str
    streams: dict[str, str]


def checked_offer(visit_id: str, sdp: str, type: str) -> str:
    """The visit id, normalised, of a browser's WebRTC offer for it (the live view's or the
    duplex's); :class:`InputError` for a bad visit id, a description that is not an offer,
    or an SDP that is not one (or over 100 kB)."""
    try:
        visit = str(uuid.UUID(visit_id))
    except (ValueError, TypeError) as exc:
        raise InputError(f"not a visit id: {visit_id!r}") from exc
    if type != "offer":
        raise InputError(f"the browser's description must be an offer, not {type!r}")
    if not isinstance(sdp, str) or not sdp.startswith("v=0") or len(sdp) > 100_000:
        raise InputError("the offer is not an SDP session description")
    return visit


class LiveBridge:
    """WebRTC answers for the local viewer: one peer connection per visit view (its four
    cameras and its audio, :meth:`answer_visit`), or per camera (:meth:`answer`).

    Parameters
    ----------
    client : PhysicianClient
        The signed-in client of the hospital whose relay the views come from.
    codec : {"VP8", "H264"}, optional
        What the browser gets (see the module docstring for why VP8 is the default).
    clock : {"capture", "handover"}, optional
        What the RTP timestamps follow (:class:`RelayVideoTrack`).

    Attributes
    ----------
    views : dict
        The one-camera connections: their feed and track.
    visits : dict
        The visit connections (:class:`VisitView`).

    Examples
    --------
    >>> bridge = LiveBridge(client)  # doctest: +SKIP
    >>> got = await bridge.answer_visit(visit_id, offer_sdp, "offer")  # doctest: +SKIP
    >>> got.streams  # doctest: +SKIP
    {'0': 'camera-1', '1': 'camera-2', '2': 'camera-3', '3': 'camera-4', '4': 'audio'}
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
        self.visits: dict[RTCPeerConnection, VisitView] = {}
        self._closed = False

    def _check(self, visit_id: str, sdp: str, type: str) -> str:
        """The visit id, normalised, once the offer passes (:class:`InputError` if not)."""
        if self._closed:
            raise LiveUnavailable("the live bridge is closed")
        return checked_offer(visit_id, sdp, type)

    def _video(self, pc: RTCPeerConnection, track: MediaStreamTrack) -> RTCRtpTransceiver:
        transceiver = pc.addTransceiver(track, direction="sendonly")
        wanted = f"video/{self.codec}"
        codecs = RTCRtpSender.getCapabilities("video").codecs
        preferred = [c for c in codecs if c.mimeType == wanted]
        preferred += [c for c in codecs if c.mimeType == "video/rtx"]
        transceiver.setCodecPreferences(preferred)
        return transceiver

    def _watch(self, pc: RTCPeerConnection) -> None:
        @pc.on("connectionstatechange")
        async def _state() -> None:
            if pc.connectionState in ("failed", "closed"):
                await self._drop(pc)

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
        visit = self._check(visit_id, sdp, type)
        if not isinstance(camera, int) or not 1 <= camera <= 4:
            raise InputError(f"camera must be 1..4, not {camera!r}")
        feed = RelayFeed(self.client, visit, f"camera-{camera}")
        await feed.open()
        track = RelayVideoTrack(feed, self.clock)
        pc = RTCPeerConnection()
        self.views[pc] = (feed, track)
        self._watch(pc)
        try:
            transceiver = self._video(pc, track)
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

    async def answer_visit(self, visit_id: str, sdp: str, type: str) -> LiveAnswer:
        """Answer the browser's offer for the whole live view of ``visit_id``: its video
        sections get ``camera-1`` .. ``camera-4`` in order, its audio section the visit's
        sound (Opus, passed through).

        Parameters
        ----------
        visit_id : str
            The visit (encounter id), in progress.
        sdp : str
            The browser's offer: up to four ``recvonly`` video sections and at most one
            ``recvonly`` audio section (at least one video section).
        type : str
            ``"offer"``.

        Returns
        -------
        LiveAnswer
            The answer (ICE candidates included, no trickle) and per ``mid`` its stream; a
            camera beyond the offer's video sections is not subscribed.

        Raises
        ------
        InputError
            A bad visit id, type or SDP, or an offer without a video section for the codec.
        LiveRefused
            The file server refused the view (not on the care team ...).
        LiveUnavailable
            The relay is unreachable or the visit is not in progress.
        """
        visit = self._check(visit_id, sdp, type)
        wanted = [*CAMERAS, AUDIO]
        feeds: dict[str, RelayFeed] = {
            s: AudioFeed(self.client, visit) if s == AUDIO else RelayFeed(self.client, visit, s)
            for s in wanted
        }
        opened = await asyncio.gather(*(f.open() for f in feeds.values()), return_exceptions=True)
        failed = [e for e in opened if isinstance(e, BaseException)]
        if failed:
            for f in feeds.values():
                await f.aclose()
            raise failed[0]
        tracks: dict[str, MediaStreamTrack] = {}
        for stream, feed in feeds.items():
            if isinstance(feed, AudioFeed):
                tracks[stream] = RelayAudioTrack(feed)
            else:
                tracks[stream] = RelayVideoTrack(feed, self.clock)
        pc = RTCPeerConnection()
        view = self.visits[pc] = VisitView(visit, feeds, tracks, {})
        self._watch(pc)
        try:
            transceivers: dict[str, RTCRtpTransceiver] = {}
            for stream, track in tracks.items():
                if stream == AUDIO:
                    t = pc.addTransceiver(track, direction="sendonly")
                    opus = [c for c in RTCRtpSender.getCapabilities("audio").codecs
                            if c.mimeType == "audio/opus"]  # fmt: skip
                    t.setCodecPreferences(opus)
                else:
                    t = self._video(pc, track)
                transceivers[stream] = t
            await pc.setRemoteDescription(RTCSessionDescription(sdp=sdp, type="offer"))
            for stream, t in transceivers.items():
                if t.mid is not None and not t.stopped:
                    view.mids[t.mid] = stream
            if "camera-1" not in view.mids.values():
                raise InputError(f"the offer has no video section that takes {self.codec}")
            for stream in [s for s in wanted if s not in view.mids.values()]:
                await transceivers[stream].stop()  # not in the offer: unsubscribed
                tracks.pop(stream).stop()
                await feeds.pop(stream).aclose()
            await pc.setLocalDescription(await pc.createAnswer())
        except InputError:
            await self._drop(pc)
            raise
        except Exception as exc:
            await self._drop(pc)
            raise InputError(f"the offer could not be answered: {exc}") from exc
        local = pc.localDescription
        log.info("live view of visit %s answered: %s (%s)", visit,
                 ", ".join(view.mids.values()), self.codec)  # fmt: skip
        return LiveAnswer(local.sdp, local.type, dict(view.mids))

    async def _drop(self, pc: RTCPeerConnection) -> None:
        one = self.views.pop(pc, None)
        pairs: list[tuple[RelayFeed, MediaStreamTrack]] = [one] if one is not None else []
        whole = self.visits.pop(pc, None)
        if whole is not None:
            pairs += [(whole.feeds[s], whole.tracks[s]) for s in whole.feeds if s in whole.tracks]
        for feed, track in pairs:
            track.stop()
            await feed.aclose()
        with contextlib.suppress(Exception):
            await pc.close()

    def stats(self) -> list[dict[str, Any]]:
        """Per open stream: its visit, stream and the feed's counts (no PHI)."""
        feeds = [feed for feed, _ in self.views.values()]
        feeds += [f for v in self.visits.values() for f in v.feeds.values()]
        return [{"visit_id": f.visit_id, "stream": f.stream, **f.stats()} for f in feeds]

    async def aclose(self) -> None:
        """Close every view (idempotent)."""
        self._closed = True
        for pc in [*self.views, *self.visits]:
            await self._drop(pc)
