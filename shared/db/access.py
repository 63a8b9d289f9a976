"""Records behind sign-in: refresh tokens and emergency ("break-glass") grants."""

from __future__ import annotations

import enum
import uuid
from datetime import datetime

from sqlalchemy import ForeignKey, String, Text, exists, select
from sqlalchemy.ext.asyncio import AsyncSession
from sqlalchemy.orm import Mapped, mapped_column

from shared.db.base import Base, IdMixin, enum_type, utcnow


class SubjectKind(enum.StrEnum):
    """Who holds a token: a person's account or a robot (a device)."""

    user = "user"
    robot = "robot"


class RefreshToken(IdMixin, Base):
    """One refresh token; only its SHA-256 is stored. Rotated at every use.

    A token is live while ``revoked_at`` is null, ``idle_expires_at`` (sliding: automatic
    logoff) and ``absolute_expires_at`` (the whole sign-in) are in the future.
    """

    __tablename__ = "refresh_token"

    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    subject_kind: Mapped[SubjectKind] = mapped_column(enum_type(SubjectKind))
    subject_id: Mapped[uuid.UUID] = mapped_column(index=True)
    family_id: Mapped[uuid.UUID] = mapped_column(index=True, comment="one sign-in's chain")
    issued_at: Mapped[datetime] = mapped_column(default=utcnow)
    idle_expires_at: Mapped[datetime]
    absolute_expires_at: Mapped[datetime]
    revoked_at: Mapped[datetime | None]


async def sign_in_is_live(
    db: AsyncSession, family_id: uuid.UUID, subject_id: uuid.UUID, now: datetime | None = None
) -> bool:
    """Whether the sign-in ``family_id`` of ``subject_id`` goes on: one of its refresh tokens
    is neither revoked (logout, reuse detection, deactivation) nor expired (automatic
    logoff). An access token naming an ended sign-in is refused at once.

    Parameters
    ----------
    db : AsyncSession
        A session on the records database.
    family_id : uuid.UUID
        The sign-in (the ``sid`` claim of an access token).
    subject_id : uuid.UUID
        Whose it must be (the token's subject).
    now : datetime, optional
        The time to judge expiry at (default: now).
    """
    now = now or utcnow()
    live = exists().where(
        RefreshToken.family_id == family_id,
        RefreshToken.subject_id == subject_id,
        RefreshToken.revoked_at.is_(None),
        RefreshToken.idle_expires_at > now,
        RefreshToken.absolute_expires_at > now,
    )
    return bool(await db.scalar(select(live)))


class BreakGlassGrant(IdMixin, Base):
    """Emergency access of a clinician to a patient outside their care team.

    Requires a reason, expires, and flags every access made under it in the audit trail.
    """

    __tablename__ = "break_glass_grant"

    user_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("user_account.id"), index=True)
    patient_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("patient.id"), index=True)
    reason: Mapped[str] = mapped_column(Text)
    granted_at: Mapped[datetime] = mapped_column(default=utcnow)
    expires_at: Mapped[datetime]
