"""The on-call roster: who answers an unscheduled encounter (a mobile unit's patient with no
booking) at a given time.

A shift names a physician or a nurse and a half-open period ``[starts_at, ends_at)``. An
unscheduled encounter opened at ``t`` goes to the physician on call at ``t`` (the shift that
began first, then the lowest id) and is escorted by the nurse on call then, the same way.
Shifts may overlap (two physicians on call is a choice, not an error).
"""

from __future__ import annotations

import uuid
from datetime import datetime

from sqlalchemy import CheckConstraint, ForeignKey, Index
from sqlalchemy.orm import Mapped, mapped_column

from shared.db.base import Base, IdMixin, utcnow


class OnCallShift(IdMixin, Base):
    """One on-call shift of a physician or nurse."""

    __tablename__ = "on_call_shift"
    __table_args__ = (
        CheckConstraint("ends_at > starts_at", name="ends_after_start"),
        Index("ix_on_call_shift_time", "starts_at", "ends_at"),
    )

    user_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("user_account.id"), index=True)
    starts_at: Mapped[datetime] = mapped_column(comment="UTC")
    ends_at: Mapped[datetime] = mapped_column(comment="UTC, exclusive")
    created_by_id: Mapped[uuid.UUID | None] = mapped_column(
        ForeignKey("user_account.id"), comment="the admin who set it"
    )
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
