"""Settings of the physician client (``TELEMED_PHYSICIAN_*``)."""

from __future__ import annotations

from pathlib import Path

from pydantic_settings import SettingsConfigDict

from shared.config import ServiceSettings


class PhysicianSettings(ServiceSettings):
    """The physician's CLI and local viewer (``port``: the local viewer's loopback port).

    Attributes
    ----------
    admin_url, server_url : str
        The admin API and the file server.
    ca_file : Path or None
        CA bundle trusted for the hospital's servers (default: the system's).
    """

    model_config = SettingsConfigDict(
        env_prefix="TELEMED_PHYSICIAN_", env_file=".env", extra="ignore", populate_by_name=True
    )

    port: int = 8480
    admin_url: str = "https://127.0.0.1:8443"
    server_url: str = "https://127.0.0.1:8444"
    ca_file: Path | None = None
