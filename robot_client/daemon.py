"""The robot daemon: a booked visit from capture to the server's acknowledgement.

One :class:`VisitRun` per visit, three tasks on one event loop:

- *capture*: source -> (ROI, distance) -> per-camera encoding in threads -> spool -> live
  sessions (:class:`shared.net.media.MediaSender`, one per camera), each camera's lossy
  layer capped at the target its session's receiver reports give (rate adaptation:
  :mod:`shared.protocol.ratecontrol`, ``TELEMED_ROBOT_RATE_ADAPTATION``, on by default;
  the exact ROI is never reduced: a unit the live link loses or delivers too late is not
  acknowledged live and goes up from the spool after :data:`LIVE_GRACE_S`); beside it the audio
  (:mod:`robot_client.audio`: microphone or synthetic voice -> Opus -> spool -> its own RTP
  session, RFC 7587), unless deselected;
- *link*: the control channel (:class:`shared.net.control.ControlClient`): opens or resumes
  the visit, opens the streams, takes acknowledgements and the server's requests; when the
  channel drops it reconnects with back-off and resumes the same visit;
- *uploader*: units the server did not acknowledge live (captured while the link was down,
  lost on the way) go up from the spool over HTTPS, idempotently.

The spool deletes a unit only when the server acknowledged it, so a frame is lost only if
the robot's disk is.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import os
import sys
import threading
import time
import uuid
from collections.abc import Callable, Container, Mapping
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import Any

import httpx
import numpy as np
from numpy.typing import NDArray

from robot_client.agenda import AdminLink, parse_time
from robot_client.audio import STREAM as AUDIO
from robot_client.audio import AudioSource, OpusEncoder
from robot_client.bedside import RECORD_KIND as BEDSIDE
from robot_client.bedside import (
    BedsideError,
    Confirmation,
    VerdictUnavailable,
    WrongPatient,
    confirm,
)
from robot_client.config import RobotSettings
from robot_client.credentials import Credentials
from robot_client.duplex import DuplexSink
from robot_client.pipeline import (
    CameraEncoder,
    EncodedUnit,
    centred_ellipse,
    default_roi,
    measure_distance,
    roi_from_polygon,
    wound_report,
)
from robot_client.positioning import PositioningReport, positioner_for, settings_config
from robot_client.sensors import SensorSet, open_sensors, sensor_body
from robot_client.sources import FrameSource, Picture, denoise_stage
from robot_client.spool import Spool
from robot_client.tap import Tap
from shared.errors import InputError
from shared.net.control import ControlClient, ControlRefused
from shared.net.media import MediaSender
from shared.protocol import control as msg
from shared.protocol.ratecontrol import RateConfig, RateController
from shared.protocol.session import SenderConfig
from shared.protocol.upload import frame_units

log = logging.getLogger(__name__)
CAMERAS = ("camera-1", "camera-2", "camera-3", "camera-4")
#: A unit not acknowledged this long after capture is uploaded from the spool (seconds).
LIVE_GRACE_S = 3.0
UPLOAD_PATH = "/ingest/visits/{visit}/streams/{stream}/units"
#: Audio chunks (20 ms each) spooled per transaction: one disk sync per 80 ms, not per 20.
AUDIO_BATCH = 4
#: A receiver's key-picture request (PLI/FIR: it lost a frame) forces a key picture, which
#: carries the exact ROI, at most this often per camera (seconds); one arriving sooner waits
#: until then. On a congested link every lost frame asks: unlimited, the forced pictures
#: were the load (``telemed bench adapt``, WiMAX at 8 Mbit/s: ~5 a second per camera).
KEY_REQUEST_GAP_S = 0.5
#: A camera's lossy layer takes a new target when it differs from the current by more than
#: this fraction (each new target reopens x264 at the next key picture).
RATE_STEP = 0.05


class VisitFailed(Exception):
    """The visit could not be opened (the server refused it for good)."""


class VisitRun:
    """One booked visit.

    Parameters
    ----------
    settings : RobotSettings
    creds : Credentials
    admin : AdminLink
    spool : Spool
    source : FrameSource
    appointment : dict
        The booking (admin's AppointmentPublic JSON).
    server_url : str
    audio : AudioSource, optional
        The visit's sound (none: the audio is deselected).
    """

    def __init__(
        self,
        settings: RobotSettings,
        creds: Credentials,
        admin: AdminLink,
        spool: Spool,
        source: FrameSource,
        appointment: dict[str, Any],
        server_url: str,
        audio: AudioSource | None = None,
    ) -> None:
        self.settings = settings
        self.creds = creds
        self.admin = admin
        self.spool = spool
        self.source = source
        self.audio = audio
        self.audio_encoder: OpusEncoder | None = None
        self.audio_units = 0
        self.appointment = appointment
        self.capture_id = str(appointment["id"])
        self.server_url = server_url.rstrip("/")
        self.visit_id: str | None = spool.visit_of(self.capture_id)
        self.link: ControlClient | None = None
        self.senders: dict[str, MediaSender] = {}
        self.live_from: dict[str, int] = {}
        self.next_index: dict[str, int] = dict.fromkeys((*CAMERAS, AUDIO), 0)
        self.put_at: dict[tuple[str, int], float] = {}
        self.encoders: dict[str, CameraEncoder] = {}
        #: Rate adaptation (TELEMED_ROBOT_RATE_ADAPTATION): one controller per camera whose
        #: lossy layer can follow it, kept across the camera's sessions (reconnects).
        self.rates: dict[str, RateController] = {}
        #: The receivers' key-picture requests, limited per camera (KEY_REQUEST_GAP_S).
        self.key_requests = KeyRequests(self.encoders)
        self.rois: dict[str, NDArray[np.bool_] | None] = dict.fromkeys(CAMERAS)
        self.connected = asyncio.Event()
        self.video_started = asyncio.Event()
        self.capture_done = False
        self.ended = False
        self.finished = False
        self.failure: str | None = None
        self.frames_captured = 0
        self.roi_method: str | None = None
        self.pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="encode")
        self.denoiser = denoise_stage(settings.denoise)  # TELEMED_ROBOT_DENOISE; None: off
        self.spool_writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="spool")
        self.http = httpx.AsyncClient(
            base_url=self.server_url, verify=creds.ssl_context(), timeout=httpx.Timeout(60.0)
        )
        self._records_in_flight: set[int] = set()
        #: The physician's calls (robot_client.duplex): recorded in WORKDIR/duplex.
        self.duplex = DuplexSink(settings.workdir / "duplex", self.server_url,
                                 creds.ssl_context() if self.server_url.startswith("https")
                                 else None, admin.token)  # fmt: skip
        self.sensors: SensorSet = open_sensors(settings.sensors)
        self.positioner = positioner_for(source, settings_config(settings), self._distance)
        self.positioning: PositioningReport | None = None
        self.state = "idle"
        self._background: set[asyncio.Task[None]] = set()
        #: The bedside confirmation (robot_client.bedside), spooled until the visit opens.
        self.bedside: Confirmation | None = None
        self._bedside_record: int | None = None
        self._bedside_ready = asyncio.Event()
        #: The newest failure worth reporting (the health endpoint): (code, Unix time).
        self.last_error: tuple[str, float] | None = None
        #: The wound report (shared.wound): due on camera N-1 after the default ROI and
        #: after each redraw, computed on the next laser-off set in its own thread.
        self.last_distance_mm: float | None = None
        self._wound_due: int | None = None
        self._wound_task: asyncio.Task[None] | None = None
        self.analysis = ThreadPoolExecutor(
            max_workers=1, thread_name_prefix="wound", initializer=background_priority
        )
        #: Distance measurements: one at a time in their own thread (see _maybe_measure).
        self.measurer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="measure")
        self._measure_task: asyncio.Task[None] | None = None
        self._measured_at: float | None = None
        #: The acceptance tap (robot_client.tap; TELEMED_ROBOT_TAP_DIR, off by default):
        #: the first exact pictures' planes, written in a thread of their own.
        self.tap: Tap | None = None
        self.tap_writer: ThreadPoolExecutor | None = None
        if settings.tap_dir is not None:
            self.tap = Tap(settings.tap_dir, source.fps)
            self.tap_writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="tap")

    # --- the whole visit -----------------------------------------------------------------

    async def run(self) -> dict[str, Any]:
        """Capture, stream, upload; returns ``{"visit", "frames_captured",
        "frames_acknowledged"}`` once the server holds everything (or the retry time ran
        out: then ``complete`` is false)."""
        self._make_encoders()  # before the link: it opens the streams while the rig positions
        link = asyncio.create_task(self._maintain_link(), name="link")
        uploader = asyncio.create_task(self._upload_loop(), name="uploader")
        try:
            if await self._confirm_bedside():
                await self._position()
                await self._capture()
            self.capture_done = True
            self.state = "uploading" if self.failure is None else "fault"
            await self._end_streams()
            deadline = time.monotonic() + self.settings.retry_s
            while time.monotonic() < deadline and self.failure is None:
                units, records = self._pending()
                if self.visit_id and self.ended and not units and not records:
                    break
                await asyncio.sleep(0.2)
        finally:
            self.finished = True
            for task in (link, uploader):
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await task
            await self._close_senders(drain=0.0)
            await self.duplex.aclose()
            if self.link is not None:
                await self.link.aclose()
            await self.http.aclose()
            self.pool.shutdown(wait=False, cancel_futures=True)
            self.analysis.shutdown(wait=False, cancel_futures=True)
            self.measurer.shutdown(wait=False, cancel_futures=True)
            self.spool_writer.shutdown(wait=True)
            self._tap_write()
            if self.tap_writer is not None:
                self.tap_writer.shutdown(wait=True)
        pending = self._pending()
        frames_pending = sum(1 for stream, _ in pending[0] if stream != AUDIO)
        return {
            "visit": self.visit_id,
            "frames_captured": self.frames_captured,
            "frames_acknowledged": self.frames_captured - frames_pending,
            "audio_units": self.audio_units,
            "records_pending": pending[1],
            "complete": not any(pending),
            "roi": self.roi_method,
            "bedside": None if self.bedside is None else self.bedside.method,
        }

    def _pending(self) -> tuple[list[tuple[str, int]], int]:
        units = list(self.spool.pending(self.capture_id))
        records = len(list(self.spool.pending_records(self.capture_id)))
        return units, records

    # --- capture -------------------------------------------------------------------------

    def _make_encoders(self) -> None:
        """The cameras' and the audio's encoders. Made before the control link starts: it
        may open the visit (and with it the live streams, one per encoder) while the rig is
        still positioning, and a stream not opened then would never go out live."""
        src = self.source
        # a source may bring its own encoders (the synthetic load source does)
        make_encoder = getattr(src, "make_encoder", None)
        for i, stream in enumerate(CAMERAS[: src.cameras]):
            if callable(make_encoder):
                self.encoders[stream] = make_encoder(i + 1)
            else:
                self.encoders[stream] = CameraEncoder(
                    i + 1, src.width, src.height, src.fps, **self._encoder_options(i, src.cameras)
                )
            s = self.settings
            enc = self.encoders[stream]
            if s.rate_adaptation and getattr(enc, "lossy_bitrate", None) is not None:
                self.rates[stream] = RateController(
                    RateConfig(min_bps=s.rate_min_bps, max_bps=s.rate_max_bps)
                )
        if self.audio is not None:
            first = self.spool.next_index(self.capture_id, AUDIO)
            self.audio_encoder = OpusEncoder(first_index=first)
            self.next_index[AUDIO] = first

    def _encoder_options(self, camera: int, cameras: int) -> dict[str, Any]:
        """Camera ``camera``'s (0-based, of ``cameras``) encoder settings: the lossy layer,
        its preset, the exact-ROI schedule (at least ``exact_fps`` exact pictures per second,
        the cameras' schedules shifted apart so that one set carries few of them)."""
        s = self.settings
        options: dict[str, Any] = {"codec": s.lossy_codec, "preset": s.x264_preset}
        if s.rate_adaptation and s.lossy_codec == "x264":  # capped from the start
            options["adaptive_bitrate"] = s.rate_max_bps
        if s.exact_fps <= 0:  # the key pictures only
            return options
        every = max(1, math.floor(self.source.fps / s.exact_fps + 1e-9))
        return {**options, "exact_every": every,
                "exact_offset": camera * every // max(1, cameras)}  # fmt: skip

    def _adapt_rates(self) -> None:
        """Give each camera's lossy layer its controller's target (:func:`apply_targets`),
        logged. Between two sets: no encoder is running."""
        for stream, current, target in apply_targets(self.encoders, self.rates):
            ctl = self.rates[stream]
            session = getattr(self.senders.get(stream), "session", None)
            rtt = getattr(session, "rtt", None)
            log.info("%s: lossy layer %.2f -> %.2f Mbit/s (%s; loss estimate %.1f %%, rtt %s)",
                     stream, current / 1e6, target / 1e6, ctl.state,
                     100 * getattr(session, "loss_estimate", 0.0),
                     "?" if rtt is None else f"{rtt * 1000:.0f} ms")  # fmt: skip

    async def _capture(self) -> None:
        loop = asyncio.get_running_loop()
        audio: asyncio.Task[None] | None = None
        if self.audio is not None and self.audio_encoder is not None:
            audio = asyncio.create_task(self._capture_audio(self.audio, self.audio_encoder))
        try:
            await self._capture_video(loop)
        finally:
            self.video_started.set()
            if audio is not None and self.audio is not None:
                self.audio.stop()
                await audio
            if self._measure_task is not None:  # its record spooled before the visit ends
                await self._measure_task
            if self._wound_task is not None:  # its record spooled before the visit ends
                await self._wound_task

    async def _capture_video(self, loop: asyncio.AbstractEventLoop) -> None:
        src = self.source
        # one set's units spooled and sent while the next set is read and encoded (the
        # spool's sync to disk off the capture path); never more than one: back-pressure
        emitting: asyncio.Task[None] | None = None
        while True:
            pictures = await src.read()
            self.video_started.set()
            if pictures is None:
                break
            if self.denoiser is not None:  # after the source's de-interlacing
                cleaned = [loop.run_in_executor(self.pool, self.denoiser, p) for p in pictures]
                pictures = list(await asyncio.gather(*cleaned))
            if pictures[0].laser_on:
                self._maybe_measure(pictures)
            if self.roi_method is None:  # the first set: frame 0 carries the exact ROI
                await self._default_rois(pictures)
            self._maybe_report_wound(pictures)
            self._adapt_rates()
            self.key_requests.due()
            jobs = [loop.run_in_executor(self.pool, self._encode, p) for p in pictures]
            units = [u for units in await asyncio.gather(*jobs) for u in units]
            self._tap_write()
            if emitting is not None:
                await emitting
            emitting = asyncio.create_task(self._emit(units))
        if emitting is not None:
            await emitting
        for stream, enc in self.encoders.items():
            await self._emit(await loop.run_in_executor(self.pool, enc.flush))
            ctl = self.rates.get(stream)
            if ctl is None:
                log.info("%s: %d units", stream, self.next_index[stream])
            else:
                log.info("%s: %d units; lossy layer at %.2f Mbit/s, %d decreases, %d increases",
                         stream, self.next_index[stream], ctl.target_bps / 1e6, ctl.decreases,
                         ctl.increases)  # fmt: skip

    async def _capture_audio(self, source: AudioSource, encoder: OpusEncoder) -> None:
        """Microphone -> Opus -> spool -> live, in batches of :data:`AUDIO_BATCH` chunks
        (Opus costs ~1 % of a core: on the event loop). Until the source ends."""
        batch: list[EncodedUnit] = []
        await self.video_started.wait()  # a source may take seconds to warm up: sound with it
        try:
            while (chunk := await source.read()) is not None:
                batch.extend(encoder.encode(chunk))
                if len(batch) >= AUDIO_BATCH:
                    await self._emit(batch)
                    batch = []
            batch.extend(encoder.flush())
            await self._emit(batch)
        except Exception as exc:  # a failing microphone must not stop the visit's video
            log.error("audio capture stopped: %s", type(exc).__name__)
            await self._emit(batch)

    def _encode(self, picture: Picture) -> list[EncodedUnit]:
        stream = f"camera-{picture.camera}"
        enc, roi, tap = self.encoders[stream], self.rois.get(stream), self.tap
        stats = getattr(enc, "stats", None)
        if tap is None or roi is None or stats is None or not tap.wants(picture.camera):
            return enc.encode(picture, roi)
        # the acceptance tap: the planes as handed to the encoder (copied first: whatever
        # it does with its input), kept when it coded this picture's ROI exactly
        planes = (picture.planes[0].copy(), picture.planes[1].copy(), picture.planes[2].copy())
        exact = stats.exact_pictures
        units = enc.encode(picture, roi)
        if stats.exact_pictures > exact:
            tap.take(picture.camera, picture.index, planes)
        return units

    def _tap_write(self) -> None:
        """Hand the tap's pictures to its writer thread once the visit has its id."""
        tap, writer = self.tap, self.tap_writer
        if tap is None or writer is None or not tap.pending or self.visit_id is None:
            return
        future = writer.submit(tap.write, self.visit_id)
        future.add_done_callback(_tap_written)

    async def _emit(self, units: list[EncodedUnit]) -> None:
        """Spool the units (one transaction, off the event loop: the sync to disk must not
        hold back the sessions' feedback), then send them live."""
        if not units:
            return
        await asyncio.get_running_loop().run_in_executor(
            self.spool_writer, self.spool.put_units, self.capture_id, units
        )
        for unit in units:
            if unit.stream == AUDIO:
                self.audio_units += 1
            else:
                self.frames_captured += 1
            self.put_at[(unit.stream, unit.index)] = time.time()
            self.next_index[unit.stream] = max(self.next_index[unit.stream], unit.index + 1)
            sender = self.senders.get(unit.stream)
            if sender is not None:
                sender.send(unit.data, unit.key, unit.captured_at, unit.index)

    async def _default_rois(self, pictures: list[Picture]) -> None:
        # one call at a time: OpenCV's DNN network is not safe to run from two threads
        loop = asyncio.get_running_loop()
        found = await loop.run_in_executor(self.pool, _rois, pictures)
        for picture, (mask, _how) in zip(pictures, found, strict=True):
            self.rois[f"camera-{picture.camera}"] = mask
        self.roi_method = found[0][1]
        self._wound_due = 0
        log.info("default ROI: %s", self.roi_method)

    def _maybe_measure(self, pictures: list[Picture]) -> None:
        """Measure this laser set off the capture loop, in its own thread, unless one
        measurement is still running or the last one began less than ``1 / measure_hz``
        before (on the source's clock): recorded files show the spot in every frame, and
        measuring each (~0.1 s of CPU per 720p set) would hold back the encoders."""
        if self._measure_task is not None and not self._measure_task.done():
            return
        at = pictures[0].captured_at
        period = 1.0 / self.settings.measure_hz
        if self._measured_at is not None and at - self._measured_at < 0.999 * period:
            return
        self._measured_at = at
        self._measure_task = asyncio.create_task(self._measure(pictures))

    async def _measure(self, pictures: list[Picture]) -> None:
        loop = asyncio.get_running_loop()
        try:
            result = await loop.run_in_executor(
                self.measurer, measure_distance, pictures, self.source.rig
            )
        except Exception as exc:  # a measurement failing must not stop the visit
            log.warning("distance measurement failed: %s", type(exc).__name__)
            result = None
        await self.positioner.observe(result)  # hold the distance; the laser interlock
        if result is None:
            return
        self.last_distance_mm = float(result["distance_mm"])
        body = {k: result.get(k) for k in ("distance_mm", "interval_mm", "confidence", "method")}
        body["measured_at"] = _iso(float(result["measured_at"]))
        per_camera = result.get("per_camera_mm")
        if per_camera and all(v is not None for v in per_camera):
            body["per_camera_mm"] = per_camera
        record = self.spool.put_record(self.capture_id, "distance", body)
        await self._send_record(record, "distance", body)

    def _maybe_report_wound(self, pictures: list[Picture]) -> None:
        """Start the due wound report on this set if it is laser-off, a distance is known
        and no report is running (the analysis takes about a second: off the capture)."""
        ref = self._wound_due
        if ref is None or pictures[0].laser_on or self.last_distance_mm is None:
            return
        if self._wound_task is not None and not self._wound_task.done():
            return
        roi = self.rois.get(f"camera-{ref + 1}")
        if roi is None or ref >= len(pictures):
            return
        self._wound_due = None
        self._wound_task = asyncio.create_task(
            self._report_wound(pictures, roi, ref, self.last_distance_mm)
        )

    async def _report_wound(
        self, pictures: list[Picture], roi: NDArray[np.bool_], ref: int, distance_mm: float
    ) -> None:
        loop = asyncio.get_running_loop()
        try:
            body = await loop.run_in_executor(
                self.analysis, wound_report, pictures, self.source.rig, roi, distance_mm, ref
            )
        except Exception as exc:  # the analysis failing must not stop the visit
            log.warning("wound report failed: %s", type(exc).__name__)
            return
        record = self.spool.put_record(self.capture_id, "wound", body)
        log.info("wound report on camera-%d", ref + 1)
        await self._send_record(record, "wound", body)

    async def _send_record(self, record: int, kind: str, body: dict[str, Any]) -> None:
        link = self.link
        if link is None or not self.connected.is_set() or self.visit_id is None:
            return
        if record in self._records_in_flight:
            return
        self._records_in_flight.add(record)
        try:
            await link.request(
                msg.Measurement, visit_id=self.visit_id, kind=kind,
                record_id=f"{self.capture_id}-{record}", body=body,
            )  # fmt: skip
            self.spool.acknowledge_record(record)
        except ControlRefused as exc:
            log.error("the server refused a %s measurement: %s", kind, exc.code)
            if exc.code == "invalid":
                self.spool.acknowledge_record(record)  # it will never be accepted: drop
        except ConnectionError:
            pass
        finally:
            self._records_in_flight.discard(record)

    def _distance(self, pictures: list[Picture]) -> dict[str, Any] | None:
        return measure_distance(pictures, self.source.rig)

    async def _confirm_bedside(self) -> bool:
        """The bedside confirmation before capture (state ``positioning``: the robot is at
        the bedside; :mod:`robot_client.bedside`), spooled until the visit opens with it. A
        code the robot cannot check itself (an MRN), or one that names another patient,
        waits for the server's verdict. False: the server refused the visit (no capture).

        Raises
        ------
        WrongPatient
            The wristband names another patient (or the nurse said no).
        NotConfirmed
            No confirmation where the settings require one.
        VerdictUnavailable
            An MRN code, and no server to check it within ``bedside_verdict_s``.
        """
        self.state = "positioning"
        kept = [(r, b) for r, k, b in self.spool.pending_records(self.capture_id) if k == BEDSIDE]
        if kept:  # the daemon restarted before the server had it
            self._bedside_record, body = kept[-1]
            self.bedside = Confirmation.from_body(body)
        elif self.visit_id is None and self.spool.next_index(self.capture_id, CAMERAS[0]) == 0:
            try:
                self.bedside = await confirm(self.source, self.appointment, self.settings,
                                             self.pool)  # fmt: skip
            except BedsideError as exc:
                self._error(exc.slug)
                raise
            self._bedside_record = self.spool.put_record(
                self.capture_id, BEDSIDE, self.bedside.body()
            )
        # else: a capture resumed after a restart, confirmed (or not) before its first frame
        self._bedside_ready.set()
        verdict = None if self.bedside is None else self.bedside.verdict
        if verdict not in ("mismatch", "server"):
            return True
        deadline = time.monotonic() + self.settings.bedside_verdict_s
        while not self.connected.is_set() and self.failure is None:
            if time.monotonic() >= deadline:
                break
            await asyncio.sleep(0.1)
        if verdict == "mismatch" or (self.failure or "").startswith("wrong-patient"):
            self._error("wrong-patient")
            raise WrongPatient(
                "the wristband names another patient than the booking's: the visit is "
                "stopped, nothing was captured"
            )
        if self.failure is not None:
            return False
        if not self.connected.is_set():
            self._error("bedside-unchecked")
            raise VerdictUnavailable(
                f"the server was not reached within {self.settings.bedside_verdict_s:g} s to "
                "check the wristband's code: the visit does not start"
            )
        log.info("bedside: the server confirmed the wristband")
        return True

    def _error(self, code: str) -> None:
        """Remember a failure for the health endpoint (a code, never PHI)."""
        self.last_error = (code, time.time())

    async def _position(self) -> None:
        """The positioning phase before capture (state ``positioning``): the simulated rig
        moves to the prescribed distance (:mod:`robot_client.positioning`); file and device
        sources skip it and log the base's commands during the visit."""
        src: Any = self.source
        arrival = self.settings.sim_arrival_mm
        if arrival is not None and callable(getattr(src, "move_rig", None)):
            src.move_rig(arrival - src.truth_distance())  # where the simulated robot stopped
        self.state = "positioning"
        log.info("state: positioning")
        try:
            self.positioning = await self.positioner.run_phase(self.pool)
        except Exception as exc:  # positioning failing must not stop the visit
            log.error("positioning failed: %s", type(exc).__name__)
        self.state = "in-visit"
        log.info("state: in visit")

    async def _upload_sensors(self) -> None:
        """The physician asked for the patient's vitals: read the sensors, spool the readings
        as one ``sensors`` record and send it (again on a reconnect if need be)."""
        try:
            readings = await self.sensors.read_all()
        except Exception as exc:  # a sensor failing must not stop the visit
            log.warning("sensors not read: %s", type(exc).__name__)
            return
        if not readings:
            log.info("sensor request: no sensor answered")
            return
        body = sensor_body(readings)
        record = self.spool.put_record(self.capture_id, "sensors", body)
        log.info("sensor request: %d readings", len(readings))  # counts only: vitals are PHI
        await self._send_record(record, "sensors", body)

    # --- the control channel -------------------------------------------------------------

    async def _maintain_link(self) -> None:
        backoff = 0.5
        while not self.finished:
            try:
                await self._connect()
                backoff = 0.5
                assert self.link is not None
                await self.link.closed.wait()
                log.warning("control channel closed; reconnecting")
            except VisitFailed as exc:
                self.failure = str(exc)
                self._error(self.failure.split(":")[0])
                log.error("visit refused: %s", exc)
                return
            except (OSError, ConnectionError, TimeoutError, httpx.HTTPError) as exc:
                self._error("server-unreachable")
                log.info("server not reachable (%s); retrying in %.1f s", type(exc).__name__,
                         backoff)  # fmt: skip
            except Exception as exc:
                self._error("control-failed")
                log.exception("control channel failed: %s", type(exc).__name__)
            self.connected.clear()
            await self._close_senders(drain=0.0)
            if self.link is not None:
                await self.link.aclose()
                self.link = None
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, 5.0)

    async def _connect(self) -> None:
        token = await self.admin.token()
        url = self.server_url.replace("https://", "wss://").replace("http://", "ws://")
        ssl_context = self.creds.ssl_context() if url.startswith("wss://") else None
        link = ControlClient(url + "/control", token, ssl_context, self._on_message)
        await link.connect()
        self.link = link
        await self._bedside_ready.wait()  # the visit opens with its bedside confirmation
        try:
            opened = await link.request(
                msg.OpenVisit, appointment_id=self.capture_id,
                started_at=parse_time(self.appointment["starts_at"])
                if self.frames_captured == 0 else time.time(),
                bedside=None if self.bedside is None else self.bedside.wire(),
            )  # fmt: skip
        except ControlRefused as exc:
            log.warning("the server refused to open the visit: %s (%s)", exc.code, exc.detail)
            if exc.code in ("not-booked", "outside-booking", "forbidden", "wrong-patient"):
                raise VisitFailed(f"{exc.code}: {exc.detail}") from None
            raise ConnectionError(exc.code) from None
        if self.visit_id is not None and self.visit_id != opened.visit_id:
            raise VisitFailed("the server opened another visit than the one captured")
        self.visit_id = opened.visit_id
        self.spool.bind(self.capture_id, opened.visit_id)
        if self._bedside_record is not None:  # the server holds the confirmation now
            self.spool.acknowledge_record(self._bedside_record)
            self._bedside_record = None
        if not self.capture_done:
            for stream, enc in self.encoders.items():
                await self._open_stream(link, stream, enc)
            if self.audio_encoder is not None:
                await self._open_stream(link, AUDIO, self.audio_encoder)
        self.connected.set()
        log.info("visit %s %s", "resumed" if opened.resumed else "opened", self.visit_id)
        for record, kind, body in list(self.spool.pending_records(self.capture_id)):
            if kind != BEDSIDE:  # that one travels with open_visit
                await self._send_record(record, kind, body)
        if self.capture_done:
            await self._end_streams()

    async def _open_stream(
        self, link: ControlClient, stream: str, enc: CameraEncoder | OpusEncoder
    ) -> None:
        first = self.next_index[stream]
        if stream == AUDIO:
            width, height, fps, config = 0, 0, 50.0, SenderConfig.audio()
        else:
            src = self.source
            width, height, fps, config = src.width, src.height, src.fps, SenderConfig()
        ready = await link.request(
            msg.OpenStream, visit_id=self.visit_id, stream=stream, first_index=first,
            codec=enc.codec, width=width, height=height, fps=fps,
        )  # fmt: skip
        on_key = enc.request_key if stream == AUDIO else partial(self.key_requests.request, stream)
        sender = MediaSender(
            (ready.host, ready.port), self.creds.device_key, config,
            salt=bytes.fromhex(ready.salt), on_key_request=on_key,
        )  # fmt: skip
        sender.session.rate = self.rates.get(stream)  # the reports drive the camera's rate
        await sender.start()
        log.info("%s -> %s:%d (from index %d)", stream, ready.host, ready.port, first)
        enc.request_key()  # a fresh session starts with a key unit
        old = self.senders.pop(stream, None)
        if old is not None:
            await old.aclose(drain=0.0)
        self.senders[stream] = sender
        self.live_from[stream] = first

    async def _on_message(self, m: Any) -> None:
        if isinstance(m, msg.Stored):
            await self._acknowledge(m.stream, msg.expand(m.ranges))
        elif isinstance(m, msg.Request):
            log.info("server request: %s (stream %s)", m.what, m.stream or "all")
            if m.what == "key_frame":
                for stream, enc in self.encoders.items():
                    if m.stream in (None, stream):
                        enc.request_key()
            elif m.what == "roi" and m.polygon:
                src = self.source
                try:
                    mask = roi_from_polygon(m.polygon, src.width, src.height)
                except InputError as exc:
                    log.warning("ROI redraw refused: %s", exc)
                    return
                for stream in self.encoders:
                    if m.stream in (None, stream):
                        self.rois[stream] = mask
                        self.encoders[stream].request_key()
                self._wound_due = int(m.stream.split("-")[1]) - 1 if m.stream else 0
            elif m.what == "sensors":  # off the reader: the reply must get through
                task = asyncio.create_task(self._upload_sensors())
                self._background.add(task)
                task.add_done_callback(self._background.discard)
            elif m.what == "end_visit":
                self.source_stop()
            elif m.what == "duplex":
                self.duplex.start(m.visit_id)
        elif isinstance(m, msg.Error):
            log.warning("server: %s", m.code)

    async def _acknowledge(self, stream: str, indices: list[int]) -> None:
        """Drop the payloads the server holds from the spool, in the spool's writer thread
        (its transaction syncs to disk, and it waits for the spool's lock while a set is
        being written: neither may stall the event loop that sends the sessions' frames);
        in order with the sets spooled before."""
        loop = asyncio.get_running_loop()
        try:
            await loop.run_in_executor(
                self.spool_writer, self.spool.acknowledge, self.capture_id, stream, indices
            )
        except RuntimeError:  # the writer is shut down (the visit is over): here, then
            self.spool.acknowledge(self.capture_id, stream, indices)

    def source_stop(self) -> None:
        stop = getattr(self.source, "stop", None)
        if callable(stop):
            stop()

    async def _end_streams(self) -> None:
        link = self.link
        if link is None or not self.connected.is_set() or self.visit_id is None or self.ended:
            return
        try:
            streams = list(self.senders)
            await self._close_senders(drain=1.0)  # repairs of the last frames first
            for stream in streams:
                await link.request(msg.StreamEnd, visit_id=self.visit_id, stream=stream,
                                   last_index=self.next_index[stream] - 1)  # fmt: skip
            await link.request(msg.EndVisit, visit_id=self.visit_id,
                               frames={s: self.next_index[s] for s in self._streams()})  # fmt: skip
            self.ended = True
        except (ConnectionError, ControlRefused) as exc:
            log.info("ending the visit's streams failed (%s); will retry", exc)

    def _streams(self) -> list[str]:
        """The visit's streams: its cameras, and the audio unless deselected."""
        return [*self.encoders, *([AUDIO] if self.audio_encoder is not None else [])]

    async def _close_senders(self, drain: float) -> None:
        senders, self.senders = self.senders, {}
        await asyncio.gather(*(s.aclose(drain=drain) for s in senders.values()),
                             return_exceptions=True)  # fmt: skip

    # --- uploads from the spool ----------------------------------------------------------

    async def _upload_loop(self) -> None:
        while not self.finished:
            await self.connected.wait()
            try:
                sent = await self._upload_due()
            except (httpx.HTTPError, OSError) as exc:
                self._error("upload-failed")
                log.info("upload failed (%s); retrying", type(exc).__name__)
                sent = 0
            await asyncio.sleep(0.05 if sent else 0.5)

    def _due(self, stream: str, index: int, now: float) -> bool:
        if self.capture_done and self.ended:
            return True
        if index < self.live_from.get(stream, 0):
            return True
        put = self.put_at.get((stream, index))
        return put is None or now - put > LIVE_GRACE_S

    async def _upload_due(self) -> int:
        if self.visit_id is None:
            return 0
        now = time.time()
        batch: dict[str, list[EncodedUnit]] = {}
        size = 0
        for stream, index in self.spool.pending(self.capture_id):
            if not self._due(stream, index, now):
                continue
            unit = self.spool.load(self.capture_id, stream, index)
            batch.setdefault(stream, []).append(unit)
            size += len(unit.data)
            if size >= self.settings.upload_batch_bytes:
                break
        sent = 0
        for stream, units in batch.items():
            sent += await self._upload(stream, units)
        return sent

    async def _upload(self, stream: str, units: list[EncodedUnit]) -> int:
        body = frame_units([(u.index, u.data, u.key, u.captured_at) for u in units])
        headers = {"Authorization": f"Bearer {await self.admin.token()}",
                   "Content-Type": "application/octet-stream"}  # fmt: skip
        resp = await self.http.post(
            UPLOAD_PATH.format(visit=self.visit_id, stream=stream), content=body, headers=headers
        )
        if resp.status_code == 404:  # the server restarted and forgot the visit: reopen
            if self.link is not None:
                await self.link.aclose()
            return 0
        resp.raise_for_status()
        stored = msg.expand([tuple(r) for r in resp.json()["stored"]])
        return self.spool.acknowledge(self.capture_id, stream, stored)


class KeyRequests:
    """The receivers' key-picture requests (PLI/FIR), at most one forced key picture per
    ``gap_s`` per camera; a request within the gap is kept and served by :meth:`due` once
    the gap has passed (the daemon calls it before each set). The server's own requests (a
    physician's key frame, an ROI redraw) do not come through here.

    Parameters
    ----------
    encoders : mapping
        Stream name -> encoder (``request_key()``).
    gap_s : float
        Seconds between forced key pictures of one camera.
    clock : callable
        Seconds (monotonic).

    Attributes
    ----------
    forced, deferred : int
        Requests served at once, and those that waited.
    """

    def __init__(
        self,
        encoders: Mapping[str, Any],
        gap_s: float = KEY_REQUEST_GAP_S,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.encoders, self.gap_s, self.clock = encoders, gap_s, clock
        self._last: dict[str, float] = {}
        self._waiting: set[str] = set()
        self.forced = self.deferred = 0

    def request(self, stream: str) -> None:
        """A receiver of ``stream`` asked for a key picture."""
        now = self.clock()
        last = self._last.get(stream)
        if last is not None and now - last < self.gap_s:
            if stream not in self._waiting:
                self.deferred += 1
                self._waiting.add(stream)
            return
        self._force(stream, now)

    def due(self) -> None:
        """Serve the requests whose gap has passed."""
        now = self.clock()
        for stream in sorted(self._waiting):
            if now - self._last[stream] >= self.gap_s:
                self._waiting.discard(stream)
                self._force(stream, now)

    def _force(self, stream: str, now: float) -> None:
        self._last[stream] = now
        self.forced += 1
        self.encoders[stream].request_key()


def apply_targets(
    encoders: Mapping[str, CameraEncoder], rates: Mapping[str, RateController]
) -> list[tuple[str, float, float]]:
    """Hand each controller's target to its camera's lossy layer where it moved by more
    than :data:`RATE_STEP` of the layer's current cap (the encoder takes it at its next
    key picture); returns ``(stream, old bit/s, new bit/s)`` of each change. Each
    controller learns first what its layer actually produced of late (cheap pictures
    spend less than the cap: :meth:`~shared.protocol.ratecontrol.RateController.
    note_sending`)."""
    changes = []
    for stream, ctl in rates.items():
        enc = encoders[stream]
        ctl.note_sending(enc.lossy_rate_bps)
        current, target = enc.lossy_bitrate, ctl.target_bps
        if current is None or abs(target - current) <= RATE_STEP * current:
            continue
        if enc.set_bitrate(target):
            changes.append((stream, current, target))
    return changes


def _tap_written(future: Any) -> None:
    exc = future.exception()
    if exc is not None:  # a diagnostic: it must not stop the visit
        log.warning("acceptance tap not written: %s", exc)
    elif future.result():
        log.info("acceptance tap: %d exact pictures written", len(future.result()))


def _rois(pictures: list[Picture]) -> list[tuple[NDArray[np.bool_], str]]:
    out = []
    for p in pictures:
        try:
            out.append(default_roi(p))
        except Exception as exc:  # the analysis failing must not stop the visit
            log.warning("wound segmentation failed (%s): centred ellipse", type(exc).__name__)
            out.append((centred_ellipse(p.width, p.height), "centred-ellipse"))
    return out


#: How much less the wound analysis's thread gets the CPU than the live pipeline (nice).
BACKGROUND_NICE = 10


def background_priority() -> None:
    """Lower the calling thread's scheduling priority by :data:`BACKGROUND_NICE` (Linux,
    where a thread has its own nice value; elsewhere nothing). The wound report (~1.5 s of
    CPU for a 720p set) then takes what the live encoders leave instead of holding back
    their frames (``telemed bench robot``: 720p capture-to-sent p99 with a report running)."""
    if not sys.platform.startswith("linux"):
        return
    with contextlib.suppress(OSError):
        tid = threading.get_native_id()
        nice = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(19, nice + BACKGROUND_NICE))


def _iso(ts: float) -> str:
    from datetime import UTC, datetime

    return datetime.fromtimestamp(ts, UTC).isoformat().replace("+00:00", "Z")


async def next_booking(
    admin: AdminLink, wait_s: float, skip: Container[str] = ()
) -> dict[str, Any] | None:
    """The current or next booking (one whose start has passed but whose end has not comes
    first), polling with back-off for up to ``wait_s`` seconds; bookings whose id is in
    ``skip`` (visits that failed for good) are passed over."""
    deadline = time.monotonic() + wait_s
    backoff = 1.0
    while True:
        items = await admin.agenda()
        now = time.time()
        items = [a for a in items if parse_time(a["ends_at"]) > now and str(a["id"]) not in skip]
        if items:
            return min(items, key=lambda a: parse_time(a["starts_at"]))
        if time.monotonic() >= deadline:
            return None
        await asyncio.sleep(backoff)
        backoff = min(backoff * 2, 15.0)


def new_id() -> str:
    return uuid.uuid4().hex
