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
    port : int
        HTTPS port of the API and the control channel.
    tls : bool
        Serve HTTPS (default) with ``tls_cert_file`` / ``tls_key_file``, or the local CA's
        server certificate under ``<workdir>/tls``.
    admin_url : str or None
        The admin service physicians sign in at (default: the URL ``telemed admin serve``
        recorded in the workdir).
    media_host : str
        Address the UDP media sessions bind to.
    media_first_port, media_last_port : int
        The UDP port range of the sessions (one even/odd pair per stream).
    media_announce : str or None
        ``HOST:FIRST-LAST`` told to robots instead of the bound range (NAT, containers, an
        emulated link in between); the range has the same length.
    storage_url : str or None
        Blob store: a directory (the RAID volume; default ``<workdir>/storage``) or
        ``s3://bucket/prefix?endpoint=URL&region=R``.
    storage_floor_bytes : int
        Free space below which new visits are refused (bytes); what is stored is kept.
    storage_reserve_bytes : int
        Free space a write may never eat into (bytes, local volume): a write that would is
        refused (the robot keeps the units in its spool), so the volume never fills up.
    visit_quota_bytes : int
        Media bytes one visit may store (plaintext); past it the visit's further units are
        refused with ``quota`` (the robot is told and keeps them; what is stored stays).
    segment_frames, segment_seconds : int, float
        A stream's units are sealed into an object after this many units or seconds.
    deadline_ms : float
        A frame is live when complete within this many ms of its first packet.
    max_visits : int
        Visits ingested at once (each takes up to five port pairs).
    live_queue_units, live_queue_bytes : int
        A live viewer's queue at most (units, bytes); beyond it the viewer skips to the next
        key unit (``file_server.relay``).
    live_key_interval_s : float
        Key-unit requests for live viewers at most one per stream this often.
    live_recheck_s : float
        A live viewer's access (account, sign-in, care team) is checked again this often.
    """

    model_config = SettingsConfigDict(
        env_prefix="TELEMED_SERVER_", env_file=".env", extra="ignore", populate_by_name=True
    )

    port: int = Field(default=8444, ge=1, le=65535)
    tls: bool = True
    tls_cert_file: Path | None = None
    tls_key_file: Path | None = None
    admin_url: str | None = None
    media_host: str = "127.0.0.1"
    media_first_port: int = Field(default=50000, ge=1024, le=65534)
    media_last_port: int = Field(default=50199, ge=1025, le=65535)
    media_announce: str | None = None
    storage_url: str | None = None
    storage_floor_bytes: int = Field(default=256 << 20, ge=0)
    storage_reserve_bytes: int = Field(default=64 << 20, ge=0)
    visit_quota_bytes: int = Field(default=64 << 30, ge=1 << 16)
    segment_frames: int = Field(default=32, ge=1, le=4096)
    segment_seconds: float = Field(default=0.5, gt=0, le=60)
    deadline_ms: float = Field(default=200.0, gt=0, le=10_000)
    max_visits: int = Field(default=16, ge=1, le=1000)
    live_queue_units: int = Field(default=30, ge=1, le=10_000)
    live_queue_bytes: int = Field(default=8 << 20, ge=1 << 16, le=1 << 30)
    live_key_interval_s: float = Field(default=0.5, ge=0, le=60)
    live_recheck_s: float = Field(default=5.0, gt=0, le=3600)

    @property
    def resolved_storage(self) -> str:
        """The blob store's location (a path or an ``s3://`` URL)."""
        return self.storage_url or str(self.workdir / "storage")
