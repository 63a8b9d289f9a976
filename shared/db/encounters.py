"""Visits (FHIR Encounter, class VR: virtual): a robot visit escorted by a nurse, and the
physicians' comments on it, kept as an append-only history of versions."""

from __future__ import annotations

import enum
import uuid
from datetime import datetime
from typing import TYPE_CHECKING

from sqlalchemy import JSON, CheckConstraint, ForeignKey, String, Text, UniqueConstraint, select
from sqlalchemy.orm import Mapped, column_property, mapped_column

from shared.db.base import Base, IdMixin, TimestampMixin, enum_type, utcnow


class EncounterStatus(enum.StrEnum):
    """FHIR ``EncounterStatus`` subset."""

    planned = "planned"
    in_progress = "in-progress"
    completed = "completed"
    cancelled = "cancelled"


class EncounterComment(IdMixin, Base):
    """One version of a visit's comments: who wrote it, when, under break-glass or not.

    Never updated, never deleted (database triggers refuse it): an edit is a new version,
    and the newest version is the visit's :attr:`Encounter.comments`.
    """

    __tablename__ = "encounter_comment"
    __table_args__ = (
        UniqueConstraint("encounter_id", "version"),
        {"info": {"append_only": True}},
    )

    encounter_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("encounter.id"))
    version: Mapped[int] = mapped_column(comment="1, 2, ... per visit")
    author_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("user_account.id"))
    written_at: Mapped[datetime] = mapped_column(default=utcnow, comment="UTC")
    body: Mapped[str] = mapped_column(Text, comment="the physician's notes (PHI)")
    break_glass: Mapped[bool] = mapped_column(
        default=False, comment="written under an emergency grant"
    )


class Encounter(IdMixin, TimestampMixin, Base):
    """One visit: robot, nurse, physician, patient, start, duration, the bedside
    confirmation of the patient (how, by whom, when; ``bedside_method`` null: not opened
    by a robot), physician's comments (the newest version of its :class:`EncounterComment`
    history, read-only here), and for store and forward: the units per stream the robot
    says it captured (``frames_expected``) and when the server first held all of them
    (``stored_at``)."""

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
    bedside_method: Mapped[str | None] = mapped_column(
        String(8), comment="patient confirmed at the bedside by: qr, screen or none"
    )
    bedside_confirmed_by: Mapped[uuid.UUID | None] = mapped_column(
        ForeignKey("user_account.id"), comment="the booking's nurse who confirmed"
    )
    bedside_confirmed_at: Mapped[datetime | None] = mapped_column(comment="UTC")
    frames_expected: Mapped[dict[str, int] | None] = mapped_column(
        JSON, comment="units per stream the robot captured (its end_visit)"
    )
    stored_at: Mapped[datetime | None] = mapped_column(
        index=True, comment="UTC: every captured unit held by the server"
    )
    if TYPE_CHECKING:
        #: The newest version of the comments (``None``: none yet); loaded with the visit.
        comments: str | None


Encounter.comments = column_property(  # type: ignore[assignment]
    select(EncounterComment.body)
    .where(EncounterComment.encounter_id == Encounter.id)
    .order_by(EncounterComment.version.desc())
    .limit(1)
    .correlate_except(EncounterComment)
    .scalar_subquery()
)
