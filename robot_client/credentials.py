"""The robot's credentials file (``telemed admin robot add ... --credentials-out FILE``)."""

from __future__ import annotations

import json
import ssl
import uuid
from dataclasses import dataclass
from pathlib import Path

from shared.errors import ConfigurationError


@dataclass(frozen=True)
class Credentials:
    """Who the robot is and whom it trusts.

    Attributes
    ----------
    robot_id : uuid.UUID
    serial_number, client_secret : str
        OAuth2 client credentials at the admin service.
    device_key : bytes
        The 32-byte pre-shared key media session keys and the spool key derive from.
    ca_pem : str
        The hospital CA certificate (PEM) the services' TLS certificates chain to.
    admin_url, server_url : str
    """

    robot_id: uuid.UUID
    serial_number: str
    client_secret: str
    device_key: bytes
    ca_pem: str
    admin_url: str
    server_url: str

    def ssl_context(self) -> ssl.SSLContext:
        """A client context trusting only the hospital CA (TLS >= 1.2)."""
        context = ssl.create_default_context(cadata=self.ca_pem)
        context.minimum_version = ssl.TLSVersion.TLSv1_2
        return context


def load_credentials(path: Path) -> Credentials:
    """Read and check a credentials file; raises :class:`ConfigurationError` with one line."""
    try:
        raw = json.loads(path.read_text())
    except OSError as exc:
        raise ConfigurationError(f"cannot read credentials {path}: {exc.strerror}") from None
    except ValueError:
        raise ConfigurationError(f"credentials {path} are not JSON") from None
    if path.stat().st_mode & 0o077:
        raise ConfigurationError(f"credentials {path} are readable by others: chmod 600 it")
    try:
        key = bytes.fromhex(raw["device_key_hex"])
        creds = Credentials(
            uuid.UUID(raw["robot_id"]),
            str(raw["serial_number"]),
            str(raw["client_secret"]),
            key,
            str(raw["ca_pem"]),
            str(raw["admin_url"]).rstrip("/"),
            str(raw["server_url"]).rstrip("/"),
        )
    except (KeyError, ValueError, TypeError) as exc:
        raise ConfigurationError(f"credentials {path} lack or garble {exc}") from None
    if len(key) != 32:
        raise ConfigurationError(f"credentials {path}: the device key is not 32 bytes")
    return creds
