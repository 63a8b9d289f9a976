"""People: patients, staff accounts and who treats whom.

FHIR names: ``Patient``; a staff account with a role is a ``Practitioner`` with a
``PractitionerRole``; the treating relation is a ``CareTeam`` participant.
"""

from __future__ import annotations

import enum
import uuid
from datetime import date, datetime

from sqlalchemy import ForeignKey, String, UniqueConstraint, false
from sqlalchemy.orm import Mapped, mapped_column

from shared.db.base import Base, IdMixin, TimestampMixin, enum_type, utcnow


class Role(enum.StrEnum):
    """What a staff account may do (PractitionerRole.code)."""

    admin = "admin"
    physician = "physician"
    nurse = "nurse"


class AdministrativeGender(enum.StrEnum):
    """FHIR ``AdministrativeGender``."""

    male = "male"
    female = "female"
    other = "other"
    unknown = "unknown"


class Patient(IdMixin, TimestampMixin, Base):
    """A patient (FHIR Patient). Every read or change is audited.

    ``unknown``: registered unidentified when a mobile unit opened an unscheduled encounter
    (no name or birth date invented: the identifier is ``unknown-<hex>``). Merged later into
    the real record, it stays as an inactive tombstone naming it (``merged_into_id``): the
    audit trail keeps referring to it, so it is never deleted.
    """

    __tablename__ = "patient"

    identifier: Mapped[str] = mapped_column(String(64), unique=True, comment="hospital MRN")
    family_name: Mapped[str] = mapped_column(String(200))
    given_name: Mapped[str] = mapped_column(String(200))
    birth_date: Mapped[date | None]
    gender: Mapped[AdministrativeGender] = mapped_column(
        enum_type(AdministrativeGender),
        default=AdministrativeGender.unknown,
    )
    ward: Mapped[str | None] = mapped_column(String(100), comment="location, e.g. ward and bed")
    active: Mapped[bool] = mapped_column(default=True)
    unknown: Mapped[bool] = mapped_column(
        default=False,
        server_default=false(),
        comment="registered unidentified at an unscheduled encounter (identifier unknown-...)",
    )
    merged_into_id: Mapped[uuid.UUID | None] = mapped_column(
        ForeignKey("patient.id"), comment="tombstone: the record this one was merged into"
    )
    merged_at: Mapped[datetime | None] = mapped_column(comment="UTC")


class User(IdMixin, TimestampMixin, Base):
    """A staff account (FHIR Practitioner + PractitionerRole)."""

    __tablename__ = "user_account"

    username: Mapped[str] = mapped_column(String(64), unique=True)
    display_name: Mapped[str] = mapped_column(String(200))
    role: Mapped[Role] = mapped_column(enum_type(Role))
    password_hash: Mapped[str] = mapped_column(String(256))
    active: Mapped[bool] = mapped_column(default=True)
    failed_sign_ins: Mapped[int] = mapped_column(
        default=0, server_default="0", comment="consecutive wrong passwords"
    )
    locked_until: Mapped[datetime | None] = mapped_column(comment="sign-in lockout end, UTC")


class CareTeamMember(Base):
    """A physician assigned to treat a patient (FHIR CareTeam.participant)."""

    __tablename__ = "care_team_member"
    __table_args__ = (UniqueConstraint("patient_id", "practitioner_id"),)

    id: Mapped[int] = mapped_column(primary_key=True, autoincrement=True)
    patient_id: Mapped[uuid.UUID] = mapped_column(
        ForeignKey("patient.id", ondelete="CASCADE"), index=True
    )
    practitioner_id: Mapped[uuid.UUID] = mapped_column(
        ForeignKey("user_account.id", ondelete="CASCADE"), index=True
    )
    assigned_at: Mapped[datetime] = mapped_column(default=utcnow)
