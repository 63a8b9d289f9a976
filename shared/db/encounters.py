"""Visits (FHIR Encounter, class VR: virtual): a robot visit escorted by a nurse."""

from __future__ import annotations

import enum
import uuid
from datetime import datetime

from sqlalchemy import CheckConstraint, ForeignKey, Text
from sqlalchemy.orm import Mapped, mapped_column

from shared.db.base import Base, IdMixin, TimestampMixin, enum_type


class EncounterStatus(enum.StrEnum):
    """FHIR ``EncounterStatus`` subset."""

    planned = "planned"
    in_progress = "in-progress"
    completed = "completed"
    cancelled = "cancelled"


class Encounter(IdMixin, TimestampMixin, Base):
    """One visit: robot, nurse, physician, patient, start, duration, physician's comments."""

    __tablename__ = "encounter"
    __table_args__ = (
        CheckConstraint("duration_s IS NULL OR duration_s >= 0", name="duration_nonnegative"),
    )

    appointment_id: Mapped[uuid.UUID | None] = mapped_column(
        ForeignKey("appointment.id"), index=True
    )
    robot_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("robot.id"), index=True)
    patient_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("patient.id"), index=True)
    practitioner_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("user_account.id"), index=True)
    nurse_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("user_account.id"), index=True)
    status: Mapped[EncounterStatus] = mapped_column(
        enum_type(EncounterStatus),
        default=EncounterStatus.planned,
    )
    period_start: Mapped[datetime] = mapped_column(comment="actualPeriod.start, UTC")
    duration_s: Mapped[float | None] = mapped_column(comment="seconds")
    comments: Mapped[str | None] = mapped_column(Text, comment="the physician's notes (PHI)")
