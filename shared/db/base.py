"""Declarative base, naming convention and column types shared by every table.

Timestamps are always timezone-aware UTC in Python. PostgreSQL stores them as
``timestamptz``; SQLite has no time zones, so :class:`UTCDateTime` stores naive UTC text
(``YYYY-MM-DD HH:MM:SS.ffffff``, which sorts and compares lexically) and re-attaches UTC
when reading. Both refuse, with a :class:`ValueError`, naive values and instants outside
:data:`EARLIEST` .. :data:`LATEST` (:func:`check_instant`; the APIs' date-time fields check
the same range, so such input is a 422 there).
"""

from __future__ import annotations

import enum
import uuid
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import DateTime, Dialect, Enum, MetaData, TypeDecorator, Uuid
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}


#: The earliest and latest instants the records hold (UTC): any birth, visit or booking fits,
#: and no time-zone conversion near them can overflow Python's years 1..9999.
EARLIEST = datetime(1900, 1, 1, tzinfo=UTC)
LATEST = datetime(2200, 12, 31, 23, 59, 59, 999999, tzinfo=UTC)


def utcnow() -> datetime:
    """The current time, timezone-aware UTC."""
    return datetime.now(UTC)


def check_instant(value: datetime) -> datetime:
    """Refuse a naive ``value`` or one outside :data:`EARLIEST` .. :data:`LATEST`.

    Parameters
    ----------
    value : datetime
        A timezone-aware instant, in any offset.

    Returns
    -------
    datetime
        ``value`` unchanged.

    Raises
    ------
    ValueError
        Naive, or out of range; the message names the range, never the value (it may reach
        a log).
    """
    if value.tzinfo is None or value.utcoffset() is None:
        raise ValueError("naive datetime: timestamps must carry a time zone")
    if not EARLIEST <= value <= LATEST:  # aware comparison: no conversion, no overflow
        raise ValueError(
            f"timestamp outside the supported range: {EARLIEST:%Y-%m-%d} to {LATEST:%Y-%m-%d} (UTC)"
        )
    return value


class UTCDateTime(TypeDecorator[datetime]):
    """A timezone-aware UTC ``datetime`` on every backend; naive or out-of-range input is
    refused (:func:`check_instant`)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        value = check_instant(value).astimezone(UTC)
        if dialect.name == "sqlite":
            return value.replace(tzinfo=None)
        return value

    def process_result_value(self, value: Any, dialect: Dialect) -> datetime | None:
        if value is None:
            return None
        moment = datetime.fromisoformat(value) if isinstance(value, str) else value
        if not isinstance(moment, datetime):
            raise TypeError(f"expected a datetime from the database, got {type(value).__name__}")
        if moment.tzinfo is None:
            return moment.replace(tzinfo=UTC)
        return moment.astimezone(UTC)


class Base(DeclarativeBase):
    """Base of every model; its metadata carries the naming convention Alembic uses."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime(), uuid.UUID: Uuid()}


class IdMixin:
    """A random UUID primary key (no information leaks through sequential ids)."""

    id: Mapped[uuid.UUID] = mapped_column(primary_key=True, default=uuid.uuid4)


class TimestampMixin:
    """Creation and last-change times, UTC."""

    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow, onupdate=utcnow)


def enum_type(enum_cls: type[enum.StrEnum]) -> Enum:
    """A portable enum column type: a checked ``VARCHAR`` holding the members' values."""
    return Enum(
        enum_cls,
        native_enum=False,
        length=32,
        values_callable=lambda members: [m.value for m in members],
        validate_strings=True,
    )
