"""Settings of the physician client (``TELEMED_PHYSICIAN_*``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import Field
from pydantic_settings import SettingsConfigDict

from shared.config import ServiceSettings

#: Where saved sign-ins live without ``TELEMED_PHYSICIAN_HOME``.
DEFAULT_HOME = Path("~/.config/telemed/physician")


class PhysicianSettings(ServiceSettings):
    """The physician's CLI and local viewer.

    Attributes
    ----------
    port : int
        The local viewer's port on 127.0.0.1 (``TELEMED_PHYSICIAN_PORT``; 0, the default: a
        free port chosen at start).
    admin_url, server_url : str
        The admin API and the file server.
    ca_file : Path or None
        CA bundle trusted for the hospital's servers (default: the system's).
    home : Path or None
        Folder of the saved sign-ins (``TELEMED_PHYSICIAN_HOME``; default
        ``~/.config/telemed/physician``).
    use_keyring : bool
        Keep the tokens in the OS keyring when a usable one exists (else in a 0600 file).
    keyring_timeout_s : float
        Longest wait for the keyring before falling back to the file (a locked or absent
        keyring never blocks a command).
    http_timeout_s : float
        Timeout of each request to the hospital's services.
    """

    model_config = SettingsConfigDict(
        env_prefix="TELEMED_PHYSICIAN_", env_file=".env", extra="ignore", populate_by_name=True
    )

    port: int = Field(default=0, ge=0, le=65535)
    admin_url: str = "https://127.0.0.1:8443"
    server_url: str = "https://127.0.0.1:8444"
    ca_file: Path | None = None
    home: Path | None = None
    use_keyring: bool = True
    keyring_timeout_s: float = Field(default=3.0, gt=0, le=60)
    http_timeout_s: float = Field(default=60.0, gt=0, le=3600)

    @property
    def resolved_home(self) -> Path:
        """The folder of saved sign-ins."""
        return (self.home or DEFAULT_HOME).expanduser()
