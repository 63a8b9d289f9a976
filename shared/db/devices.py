"""Robots (FHIR Device) with their device credentials and status."""

from __future__ import annotations

import enum
from datetime import datetime

from sqlalchemy import LargeBinary, String
from sqlalchemy.orm import Mapped, mapped_column

from shared.db.base import Base, IdMixin, TimestampMixin, enum_type


class RobotStatus(enum.StrEnum):
    """Operational status (FHIR Device.availabilityStatus-like)."""

    available = "available"
    busy = "busy"
    offline = "offline"
    maintenance = "maintenance"


class Robot(IdMixin, TimestampMixin, Base):
    """A telemedicine robot.

    Attributes
    ----------
    serial_number : str
        The device's client id when it signs in (OAuth2 client credentials).
    secret_hash : str
        Argon2 hash of the device's sign-in secret (the secret is shown once, at enrolment).
    device_key_sealed : bytes
        The 32-byte pre-shared device key that media session keys derive from (HKDF), sealed
        with the server's key-encryption key (AES-256-GCM envelope, see
        :mod:`shared.security.envelope`).
    """

    __tablename__ = "robot"

    serial_number: Mapped[str] = mapped_column(String(64), unique=True)
    display_name: Mapped[str] = mapped_column(String(200))
    location: Mapped[str | None] = mapped_column(String(200))
    status: Mapped[RobotStatus] = mapped_column(enum_type(RobotStatus), default=RobotStatus.offline)
    secret_hash: Mapped[str] = mapped_column(String(256))
    device_key_sealed: Mapped[bytes] = mapped_column(LargeBinary)
    credentials_rotated_at: Mapped[datetime | None]
    active: Mapped[bool] = mapped_column(default=True)
