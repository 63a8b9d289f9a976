"""Settings common to every service (pydantic-settings).

Each service subclasses :class:`ServiceSettings` once. Embedded defaults give a working system
under one working directory (``./telemed-data``): a SQLite file, a storage folder, generated keys
and loopback ports. Production values come from the environment or a ``.env`` file, e.g.
``TELEMED_DATABASE_URL=postgresql+asyncpg://telemed@db/telemed``.
"""

from __future__ import annotations

from pathlib import Path

from pydantic import AliasChoices, Field
from pydantic_settings import BaseSettings, SettingsConfigDict

DEFAULT_WORKDIR = Path("telemed-data")


class ServiceSettings(BaseSettings):
    """Options every service has.

    Attributes
    ----------
    workdir : Path
        Embedded data: database file, storage, keys, TLS material (``TELEMED_WORKDIR``).
    database_url : str or None
        SQLAlchemy async URL (``TELEMED_DATABASE_URL``); ``None`` means the SQLite file
        ``<workdir>/telemed.db``.
    host : str
        Listen address; loopback by default.
    port : int
        Listen port.
    """

    model_config = SettingsConfigDict(env_file=".env", extra="ignore", populate_by_name=True)

    workdir: Path = Field(
        default=DEFAULT_WORKDIR, validation_alias=AliasChoices("workdir", "TELEMED_WORKDIR")
    )
    database_url: str | None = Field(
        default=None, validation_alias=AliasChoices("database_url", "TELEMED_DATABASE_URL")
    )
    host: str = "127.0.0.1"
    port: int = Field(default=8443, ge=1, le=65535)

    @property
    def resolved_database_url(self) -> str:
        """The database URL, defaulting to the embedded SQLite file."""
        if self.database_url:
            return self.database_url
        return f"sqlite+aiosqlite:///{(self.workdir / 'telemed.db').resolve()}"

    @property
    def keys_dir(self) -> Path:
        """Folder of generated secret keys (mode 0700)."""
        return self.workdir / "keys"

    @property
    def tls_dir(self) -> Path:
        """Folder of the generated local CA and server certificate."""
        return self.workdir / "tls"
