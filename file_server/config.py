"""Settings of the file server (``TELEMED_SERVER_*``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from shared.config import ServiceSettings


class FileServerSettings(ServiceSettings):
    """The hospital file server: media ingest, storage, records API, live relay.

    Attributes
    ----------
    rtp_port_base : int
        First UDP port of the media sessions (RTP on even ports, RTCP on the next).
    storage_dir : Path or None
        Blob store root (a RAID-backed volume); default ``<workdir>/storage``.
    """

    model_config = SettingsConfigDict(
        env_prefix="TELEMED_SERVER_", env_file=".env", extra="ignore", populate_by_name=True
    )

    port: int = Field(default=8444, ge=1, le=65535)
    rtp_port_base: int = Field(default=50000, ge=1024, le=65000)
    storage_dir: Path | None = None

    @property
    def resolved_storage_dir(self) -> Path:
        return self.storage_dir or self.workdir / "storage"
