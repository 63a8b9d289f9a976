"""Settings of the robot daemon (``TELEMED_ROBOT_*``)."""

from __future__ import annotations

from pydantic import Field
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
