"""Settings of the robot daemon (``TELEMED_ROBOT_*``)."""

from __future__ import annotations

from pathlib import Path

from pydantic_settings import SettingsConfigDict

from shared.config import ServiceSettings


class RobotSettings(ServiceSettings):
    """The robot daemon.

    Attributes
    ----------
    admin_url, server_url : str
        The admin API (agenda, sign-in) and the file server (control channel, media).
    serial_number : str or None
        The robot's client id; its secret and device key live in ``<workdir>/keys``.
    ca_file : Path or None
        CA bundle trusted for the hospital's servers (default: the system's).
    """

    model_config = SettingsConfigDict(
        env_prefix="TELEMED_ROBOT_", env_file=".env", extra="ignore", populate_by_name=True
    )

    admin_url: str = "https://127.0.0.1:8443"
    server_url: str = "https://127.0.0.1:8444"
    serial_number: str | None = None
    ca_file: Path | None = None
