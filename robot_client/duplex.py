"""The robot's sink of the duplex: the physician's camera and microphone at the bedside.

When the control channel says ``request`` / ``duplex`` (a physician is calling), the daemon
opens ``wss://SERVER/ingest/visits/{visit_id}/duplex`` (its bearer token, the hospital's CA:
the robot dials out, as it does for the control channel; :mod:`file_server.duplex` says
why this is not SRTP) and receives the physician's units (:mod:`shared.protocol.duplex`):
H.264 pictures (640x360 at 15/s or less) and Opus packets (20 ms, 48 kHz mono).

What becomes of them (:class:`Recording`, in a worker thread off the event loop):

- **recorded** to ``WORKDIR/duplex/VISIT_ID-N.mkv`` (N counts the visit's calls from 1;
  the folder 0700, the file 0600): Matroska with the physician's H.264 as it came (remuxed,
  not re-encoded: FFmpeg's raw H.264 demuxer reads the first key picture's SPS/PPS as the
  stream's parameters) and the sound decoded and kept losslessly as FLAC (what the robot
  would play). **The file is PHI** (a conversation about the patient, tied to the visit):
  it stays in the daemon's workdir, is never uploaded, and nothing of it reaches the logs
  (they carry the visit id and counts);
- **shown** in a window (OpenCV's ``imshow``) where a display exists and the installed
  OpenCV has a GUI. This project installs ``opencv-python-headless`` (no GUI), so the robot
  here always records only; with a display the file is written too, since the project has
  no sound output and the sound would otherwise be lost.

Each picture is decoded (the counts say how many decoded; the window shows them); a gap in
the pictures' indices (the physician's client dropped some on a slow link) or a picture that
does not decode makes the robot ask for a key picture (``key_frame``, at most every
:data:`KEY_REQUEST_S`), and the recording goes on from there.
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import logging
import os
import ssl
from collections.abc import Awaitable, Callable
from concurrent.futures import ThreadPoolExecutor
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
from websockets.asyncio.client import ClientConnection, connect
from websockets.exceptions import ConnectionClosed, WebSocketException

from shared.protocol import duplex, live

log = logging.getLogger(__name__)

#: Key-picture requests at most this often, seconds.
KEY_REQUEST_S = 0.5
#: Audio packets held before the first picture; past them the recording starts sound-only.
AUDIO_BEFORE_VIDEO = 100
SAMPLE_RATE = 48_000
_MS = Fraction(1, 1000)
_SAMPLES = Fraction(1, SAMPLE_RATE)


def display_available() -> bool:
    """Whether a window can be shown: a display, and an OpenCV built with a GUI."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        return False
    try:
        import cv2

        info = cv2.getBuildInformation()
    except Exception:  # noqa: BLE001 - no OpenCV, no window
        return False
    gui = [line for line in info.splitlines() if line.strip().startswith("GUI:")]
    return bool(gui) and "NONE" not in gui[0]


class Recording:
    """The physician's units into one Matroska file (synchronous: run it in one thread).

    Parameters
    ----------
    path : Path
        The file (made 0600; its folder must exist).
    window : bool
        Also show the pictures in a window (:func:`display_available`).

    Attributes
    ----------
    counts : dict of str to int
        ``video`` and ``audio`` units received, ``decoded`` pictures, ``undecodable``
        pictures, ``samples`` of sound recorded, ``gaps`` in the pictures' indices.
    """

    def __init__(self, path: Path, window: bool = False) -> None:
        self.path = path
        self.window = window
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        self._file = os.fdopen(fd, "wb")
        self.counts = {"video": 0, "audio": 0, "decoded": 0, "undecodable": 0, "samples": 0,
                       "gaps": 0}  # fmt: skip
        self._out: Any = None
        self._video: Any = None
        self._audio: Any = None
        self._t0: float | None = None
        self._last_pts = -1
        self._next_index: int | None = None
        self._held: list[duplex.DuplexUnit] = []
        self._h264 = av.CodecContext.create("h264", "r")
        self._opus = av.CodecContext.create("libopus", "r")
        self._opus.sample_rate = SAMPLE_RATE
        self._opus.layout = "mono"
        self._resampler = av.AudioResampler(format="s16", layout="mono", rate=SAMPLE_RATE)
        self._audio_pts: int | None = None
        self._written = False

    def add(self, unit: duplex.DuplexUnit) -> bool:
        """Record one unit; whether a key picture should be asked for."""
        if self._t0 is None:
            self._t0 = unit.captured_at
        if unit.kind == "audio":
            self.counts["audio"] += 1
            if self._out is None:
                self._held.append(unit)
                if len(self._held) > AUDIO_BEFORE_VIDEO:
                    self._start(None)
                return False
            self._add_audio(unit)
            return False
        self.counts["video"] += 1
        gap = self._next_index is not None and unit.index != self._next_index
        self._next_index = unit.index + 1
        if gap:
            self.counts["gaps"] += 1
        if self._out is None:
            if not unit.key:
                return True
            self._start(unit.data)
        picture = self._decode(unit.data)
        if self._video is not None:
            pts = max(self._last_pts + 1, round((unit.captured_at - self._t0) * 1000))
            self._last_pts = pts
            packet = av.Packet(unit.data)
            packet.stream = self._video
            packet.time_base = _MS
            packet.pts = packet.dts = pts
            packet.is_keyframe = unit.key
            self._out.mux(packet)
        if picture is not None and self.window:
            _show(picture)
        return gap or picture is None

    def _start(self, key_unit: bytes | None) -> None:
        """Open the file's streams (video from the first key picture's parameters)."""
        out = av.open(self._file, mode="w", format="matroska")
        if key_unit is not None:
            with av.open(io.BytesIO(key_unit), mode="r", format="h264") as probe:
                self._video = out.add_stream_from_template(probe.streams.video[0])
        audio = out.add_stream("flac", rate=SAMPLE_RATE)
        audio.layout = "mono"
        audio.format = "s16"
        self._audio = audio
        self._out = out
        held, self._held = self._held, []
        for unit in held:
            self._add_audio(unit)

    def _decode(self, data: bytes) -> Any:
        try:
            frames = self._h264.decode(av.Packet(data))
        except av.FFmpegError:
            frames = []
        if not frames:
            self.counts["undecodable"] += 1
            return None
        self.counts["decoded"] += 1
        return frames[-1]

    def _add_audio(self, unit: duplex.DuplexUnit) -> None:
        assert self._t0 is not None and self._audio is not None
        try:
            frames = self._opus.decode(av.Packet(unit.data))
        except av.FFmpegError:
            return
        if self._audio_pts is None:
            self._audio_pts = max(0, round((unit.captured_at - self._t0) * SAMPLE_RATE))
        for frame in frames:
            frame.pts = None
            for pcm in self._resampler.resample(frame):
                pcm.pts = self._audio_pts
                pcm.time_base = _SAMPLES
                self._audio_pts += pcm.samples
                self.counts["samples"] += pcm.samples
                for packet in self._audio.encode(pcm):
                    self._out.mux(packet)

    def close(self) -> None:
        """Finish the file (idempotent); a call that brought nothing leaves no file."""
        if self._out is None and self._held:
            self._start(None)
        if self._out is not None:
            for packet in self._audio.encode(None):
                self._out.mux(packet)
            self._out.close()
            self._out = None
            self._written = True
        if not self._file.closed:
            self._file.close()
            if not self._written:
                self.path.unlink(missing_ok=True)
        if self.window:
            _close_window()


def _show(frame: av.VideoFrame) -> None:  # pragma: no cover - no GUI here (headless OpenCV)
    import cv2

    cv2.imshow("telemed: the physician", frame.to_ndarray(format="bgr24"))
    cv2.waitKey(1)


def _close_window() -> None:  # pragma: no cover - no GUI here (headless OpenCV)
    import cv2

    with contextlib.suppress(Exception):
        cv2.destroyAllWindows()


def call_path(folder: Path, visit_id: str) -> Path:
    """The next free ``VISIT_ID-N.mkv`` in ``folder`` (made 0700)."""
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    n = 1
    while (folder / f"{visit_id}-{n}.mkv").exists():
        n += 1
    return folder / f"{visit_id}-{n}.mkv"


class DuplexSink:
    """The daemon's end of the physician's calls during one visit.

    Parameters
    ----------
    folder : Path
        Where calls are recorded (``WORKDIR/duplex``).
    server_url : str
        The file server (``https://...``).
    ssl_context : ssl.SSLContext or None
        Trusting the hospital's CA (``None`` for ``http://`` in tests).
    token : callable
        The robot's current access token.

    Attributes
    ----------
    calls : list of dict
        Per call ended: its file and :attr:`Recording.counts` (no PHI).
    """

    def __init__(
        self, folder: Path, server_url: str, ssl_context: ssl.SSLContext | None,
        token: Callable[[], Awaitable[str]],
    ) -> None:  # fmt: skip
        self.folder = folder
        self.server_url = server_url.rstrip("/")
        self.ssl_context = ssl_context
        self.token = token
        self.calls: list[dict[str, Any]] = []
        self._task: asyncio.Task[None] | None = None
        self._tasks: set[asyncio.Task[None]] = set()
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="duplex")

    def start(self, visit_id: str) -> None:
        """A physician is calling: open the robot's end once the previous call (the server
        allows one at a time: one still here is ending) has finished its file."""
        task = asyncio.create_task(self._after(self._task, visit_id), name="duplex")
        self._task = task
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _after(self, previous: asyncio.Task[None] | None, visit_id: str) -> None:
        if previous is not None and not previous.done():
            await asyncio.wait([previous])  # (its outcome is its own; logged there)
        await self._call(visit_id)

    async def _call(self, visit_id: str) -> None:
        url = self.server_url.replace("https://", "wss://").replace("http://", "ws://")
        url += f"/ingest/visits/{visit_id}/duplex"
        try:
            ws = await connect(
                url, additional_headers={"Authorization": f"Bearer {await self.token()}"},
                ssl=self.ssl_context if url.startswith("wss://") else None,
                max_size=duplex.MAX_MESSAGE, open_timeout=20, compression=None,
            )  # fmt: skip
        except (OSError, TimeoutError, WebSocketException) as exc:
            log.warning("duplex: the server's end could not be opened (%s)", type(exc).__name__)
            return
        loop = asyncio.get_running_loop()
        recording: Recording | None = None
        reason = "closed"
        try:
            hello = live.parse_text(str(await asyncio.wait_for(ws.recv(), 20)))
            if hello.get("type") != "hello":
                reason = str(hello.get("reason") or "refused")
                return
            path = call_path(self.folder, visit_id)
            window = display_available()
            recording = await loop.run_in_executor(self._pool, Recording, path, window)
            log.info("duplex call of visit %s: %s", visit_id,
                     "shown and recorded" if window else "no display: recording")  # fmt: skip
            reason = await self._receive(ws, recording)
        except (ConnectionClosed, TimeoutError, live.LiveFormatError) as exc:
            reason = type(exc).__name__
        finally:
            with contextlib.suppress(Exception):
                await ws.close()
            if recording is not None:
                rec = recording
                await asyncio.shield(loop.run_in_executor(self._pool, rec.close))
                self.calls.append({"file": str(rec.path), **rec.counts})
                log.info("duplex call of visit %s ended (%s): %s", visit_id, reason,
                         ", ".join(f"{k} {v}" for k, v in rec.counts.items()))  # fmt: skip

    async def _receive(self, ws: ClientConnection, recording: Recording) -> str:
        loop = asyncio.get_running_loop()
        last_ask = -KEY_REQUEST_S
        async for message in ws:
            if isinstance(message, str):
                with contextlib.suppress(live.LiveFormatError):
                    body = live.parse_text(message)
                    if body["type"] == "end":
                        return str(body.get("reason") or "ended")
                continue
            try:
                unit = duplex.parse(message)
            except live.LiveFormatError:
                continue
            ask = await loop.run_in_executor(self._pool, recording.add, unit)
            if ask and loop.time() - last_ask >= KEY_REQUEST_S:
                last_ask = loop.time()
                await ws.send(live.text("key_frame"))
        return "closed"

    async def aclose(self) -> None:
        """End the call (its file finished) and the worker thread."""
        self._task = None
        tasks = list(self._tasks)
        for task in tasks:
            task.cancel()
        for task in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        self._pool.shutdown(wait=True)
