"""Robot bookings (FHIR Appointment).

A robot cannot be booked twice for overlapping times. The database enforces it: on
PostgreSQL an exclusion constraint over ``tstzrange(starts_at, ends_at, '[)')`` (btree_gist),
on SQLite a trigger; the admin service checks first inside an immediate transaction so that a
conflict is answered with the booking it collides with. Intervals are half-open: a booking
ending at 10:00 does not collide with one starting at 10:00.
"""

from __future__ import annotations

import enum
import uuid
from datetime import datetime

from sqlalchemy import CheckConstraint, ForeignKey, Index, String, Text
from sqlalchemy.orm import Mapped, mapped_column

from shared.db.base import Base, IdMixin, TimestampMixin, enum_type


class AppointmentStatus(enum.StrEnum):
    """FHIR ``AppointmentStatus`` (the subset a robot visit goes through)."""

    proposed = "proposed"
    booked = "booked"
    arrived = "arrived"
    fulfilled = "fulfilled"
    cancelled = "cancelled"
    noshow = "noshow"


#: Statuses that no longer hold the robot's time.
RELEASED_STATUSES = (AppointmentStatus.cancelled, AppointmentStatus.noshow)
RELEASED_SQL = "('cancelled', 'noshow')"


class Appointment(IdMixin, TimestampMixin, Base):
    """A robot booked for a patient visit, with the physician and the escorting nurse."""

    __tablename__ = "appointment"
    __table_args__ = (
        CheckConstraint("ends_at > starts_at", name="ends_after_start"),
        Index("ix_appointment_robot_time", "robot_id", "starts_at"),
    )

    robot_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("robot.id"))
    patient_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("patient.id"), index=True)
    practitioner_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("user_account.id"), index=True)
    nurse_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("user_account.id"), index=True)
    starts_at: Mapped[datetime]
    ends_at: Mapped[datetime]
    status: Mapped[AppointmentStatus] = mapped_column(
        enum_type(AppointmentStatus), default=AppointmentStatus.booked
    )
    description: Mapped[str | None] = mapped_column(String(500))
    cancellation_reason: Mapped[str | None] = mapped_column(Text)
