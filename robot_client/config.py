"""Settings of the robot daemon (``TELEMED_ROBOT_*``)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal, Self

from pydantic import Field, model_validator
from pydantic_settings import SettingsConfigDict

from shared.config import ServiceSettings


class RobotSettings(ServiceSettings):
    """The robot daemon.

    Attributes
    ----------
    admin_url, server_url : str or None
        Override the credentials file's admin service (agenda, sign-in) and file server
        (control channel, media, uploads).
    visit_seconds : float
        How long a simulated visit captures.
    spool_max_bytes : int
        Bound of the local encrypted spool.
    retry_s : float
        How long the daemon keeps trying an unreachable server after a capture ends.
    upload_batch_bytes : int
        Bytes of units per spool upload request.
    audio : str or None
        ``sim`` (the synthetic voice), ``off`` (the seed's deselected audio) or a microphone
        ``FORMAT:DEVICE`` (FFmpeg's ``alsa:hw:1``, ``pulse:default``); unset: ``sim`` with
        simulated cameras, ``off`` with files and devices.
    sensors : str
        The patient's network: ``sim`` (simulated sensors), ``off``, or ``bleak:ADDR,...``
        (Bluetooth LE devices through the optional `bleak`).
    target_distance_mm, distance_tolerance_mm : float
        The prescribed laser-to-skin distance the robot positions itself at, and the band
        around it its tolerance interval must lie in, mm.
    max_interval_mm : float
        A tolerance interval wider than this is not trusted: the base does not move on it.
    working_range_mm : (float, float)
        Distances the rig measures; no target inside: the laser interlock turns it off.
    positioning_steps : int
        Measurements the positioning before capture may take.
    sim_arrival_mm : float or None
        The simulator: where the robot stops at the bedside before positioning (laser to
        skin, mm); unset: the simulated patient's own distance.
    sim_healing_day : float or None
        The simulator: the wound that many days into its healing
        (:func:`shared.sim.scene.healing`: smaller, less red; its true area is in ``--once``'s
        ``sim_truth``); unset: the scene's wound as it is.
    bedside : str
        How the nurse confirms the patient before capture (:mod:`robot_client.bedside`):
        ``qr`` (the wristband's QR code shown to a camera), ``screen`` (a yes/no on the
        robot's screen: the terminal), ``qr+screen`` (the screen when no code is in view),
        ``off``.
    require_bedside : bool
        No confirmation, no visit (production): the visit does not start.
    bedside_scan_s, bedside_screen_s : float
        How long the cameras look for a wristband code, and the screen waits for the
        nurse's answer, seconds.
    bedside_verdict_s : float
        How long the robot waits for the server's check of an MRN code (or to report a
        mismatch) before it gives the visit up, seconds.
    sim_wristband : str or None
        The simulator: the text of the wristband code the nurse shows camera 1 (unset:
        none in view).
    health : str or None
        ``HOST:PORT`` of the health endpoint (``GET /health``); unset: off.
    lossy_codec : "x264" or "seed"
        The composite units' lossy layer: libx264 (live) or the seed's coder (not real time
        for four cameras).
    x264_preset : str
        The x264 preset of the lossy layer: ``superfast`` costs ~40 % less CPU than
        ``veryfast`` for the same bits at QP 27 (0.2 dB less; ``telemed bench robot``).
    exact_fps : float
        Pictures per second per camera that carry the ROI exactly (the lossless layer), at
        least: every ``floor(fps / exact_fps)``-th picture, and every key picture; 0: the key
        pictures only. ``telemed bench robot`` measures what the cameras sustain.
    measure_hz : float
        Distance measurements per second at most: a source whose every frame shows the laser
        spot (recorded files) is measured on a laser set only this often (the simulator's
        measurement slots come every ``laser_every`` frames anyway).
    opencv_threads : int
        Threads of OpenCV's own pool in the daemon's process (0: OpenCV's default, one per
        core). 1 by default: the daemon runs its stages in threads of its own (encoders,
        measurement, analysis), and OpenCV's pool beside them cost ~15 % more CPU per set
        on this 2-core machine (``telemed bench robot``).
    rate_adaptation : bool
        The cameras' lossy layers (libx264) follow the receiver's RTCP reports (loss, round
        trip, throughput: :mod:`shared.protocol.ratecontrol`), each capped at a target bit
        rate in ``[rate_min_bps, rate_max_bps]`` (below the cap about the bits of QP 27:
        :mod:`shared.codec.x264`), so a narrow link keeps the live frames on time at a lower
        quality; the exact ROI is
        never touched (what the live link loses goes up from the spool). Off: constant QP
        27 whatever the link. On by default; the seed's coder does not adapt.
    rate_min_bps, rate_max_bps : float
        Bounds of each camera's lossy-layer target, bit/s (it starts at the maximum: the
        rate factor, not the cap, sets what cheap pictures cost).
    deinterlace : str
        How interlaced sources (interlaced y4m files) are de-interlaced: a method of
        :data:`shared.vision.deinterlace.METHODS`, the vision default ``motion-adaptive``
        (bwdif's motion test, ``telemed bench deinterlace``) unless set.
    denoise : "off" or "temporal"
        The seed's "device noise reduction filters": ``temporal`` runs the motion-adaptive
        recursive filter of :mod:`shared.vision.denoise` on every camera's pictures right
        after de-interlacing (:class:`robot_client.sources.PictureDenoiser`), before the
        distance, the ROI and the encoders. The exact-ROI (lossless) layer codes what it is
        handed: with ``temporal`` the "exact" ROI is exact with respect to the *denoised*
        picture, not the sensor's. Off by default (``telemed bench denoise``: its effect
        on quality, the lossless layer's and libx264's bits, and the distance).
    tap_dir : Path or None
        An acceptance and diagnostic setting (``TELEMED_ROBOT_TAP_DIR``), **off in
        production**: it writes pictures of the patient (PHI) unencrypted. When set, the
        daemon writes the first two input pictures per camera and visit whose ROI is coded
        exactly (the pixels handed to the encoder) as ``TAP/VISIT_ID/camera-N/INDEX.y4m``
        (:mod:`robot_client.tap`; files 0600, folders 0700), for an end-to-end check
        against the physician's exported frame. Unset (the default): off.
    """

    model_config = SettingsConfigDict(
        env_prefix="TELEMED_ROBOT_", env_file=".env", extra="ignore", populate_by_name=True
    )

    admin_url: str | None = None
    server_url: str | None = None
    visit_seconds: float = Field(default=30.0, gt=0, le=24 * 3600)
    spool_max_bytes: int = Field(default=8 << 30, ge=1 << 20)
    retry_s: float = Field(default=600.0, ge=1)
    upload_batch_bytes: int = Field(default=4 << 20, ge=1 << 16)
    audio: str | None = Field(default=None, pattern=r"^(sim|off|[a-z0-9_]+:.+)$")
    agenda_wait_s: float = Field(default=60.0, ge=0, description="--once: wait for a booking")
    sensors: str = Field(default="sim", pattern=r"^(sim|off|bleak:.+)$")
    target_distance_mm: float = Field(default=600.0, gt=0, le=5000)
    distance_tolerance_mm: float = Field(default=10.0, gt=0, le=500)
    max_interval_mm: float = Field(default=60.0, gt=0, le=5000)
    working_range_mm: tuple[float, float] = (300.0, 1500.0)
    positioning_steps: int = Field(default=40, ge=1, le=10_000)
    sim_arrival_mm: float | None = Field(default=None, gt=50, le=5000)
    sim_healing_day: float | None = Field(default=None, ge=0, le=3650)
    lossy_codec: Literal["x264", "seed"] = "x264"
    x264_preset: Literal[
        "ultrafast", "superfast", "veryfast", "faster", "fast", "medium", "slow", "slower"
    ] = "superfast"
    exact_fps: float = Field(default=5.0, ge=0, le=240)
    measure_hz: float = Field(default=2.0, gt=0, le=240)
    opencv_threads: int = Field(default=1, ge=0, le=256)
    bedside: str = Field(default="qr", pattern=r"^(qr|screen|qr\+screen|off)$")
    require_bedside: bool = False
    bedside_scan_s: float = Field(default=1.0, ge=0, le=600)
    bedside_screen_s: float = Field(default=120.0, gt=0, le=3600)
    bedside_verdict_s: float = Field(default=60.0, gt=0, le=3600)
    sim_wristband: str | None = Field(default=None, min_length=1, max_length=256)
    health: str | None = Field(default=None, pattern=r"^\S+:\d{1,5}$")
    rate_adaptation: bool = True
    rate_min_bps: float = Field(default=150e3, ge=10e3, le=1e9)
    rate_max_bps: float = Field(default=4e6, ge=10e3, le=1e9)
    deinterlace: Literal[
        "motion-adaptive", "seed-sinc8", "seed-int", "lanczos4", "linear", "line-double"
    ] = "motion-adaptive"
    denoise: Literal["off", "temporal"] = "off"
    tap_dir: Path | None = None

    @model_validator(mode="after")
    def _rate_bounds(self) -> Self:
        if self.rate_min_bps > self.rate_max_bps:
            raise ValueError(
                f"rate_min_bps {self.rate_min_bps:g} is above rate_max_bps {self.rate_max_bps:g}"
            )
        return self
