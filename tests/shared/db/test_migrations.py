"""Every migration upgrades and downgrades on both databases; the models match the history."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime, timedelta
from typing import Any
from zoneinfo import ZoneInfo

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import inspect
from sqlalchemy.exc import IntegrityError

from shared.db import Appointment, Base, Patient, Robot, Role, User
from shared.db.engine import make_engine, make_sessionmaker
from shared.db.migrate import current_revision, downgrade, upgrade


async def _tables(url: str) -> set[str]:
    engine = make_engine(url)
    try:
        async with engine.connect() as conn:
            return set(await conn.run_sync(lambda c: inspect(c).get_table_names()))
    finally:
        await engine.dispose()


async def test_round_trip(db_url: str) -> None:
    expected = set(Base.metadata.tables)
    assert expected <= await _tables(db_url)
    await downgrade(db_url, "base")
    assert (await _tables(db_url)) - {"alembic_version"} == set()
    await upgrade(db_url)
    assert expected <= await _tables(db_url)
    engine = make_engine(db_url)
    try:
        async with engine.connect() as conn:
            assert await current_revision(conn) == "0011"
    finally:
        await engine.dispose()


async def test_models_match_migrations(db_url: str) -> None:
    engine = make_engine(db_url)
    try:
        async with engine.connect() as conn:

            def diff(sync_conn: Any) -> list[Any]:
                ctx = MigrationContext.configure(sync_conn, opts={"compare_type": True})
                return list(compare_metadata(ctx, Base.metadata))

            assert await conn.run_sync(diff) == []
    finally:
        await engine.dispose()


async def _people(db: Any) -> dict[str, uuid.UUID]:
    ids = {k: uuid.uuid4() for k in ("robot", "patient", "doc", "nurse")}
    db.add_all(
        [
            Robot(
                id=ids["robot"],
                serial_number="R",
                display_name="r",
                secret_hash="x",
                device_key_sealed=b"x",
            ),
            Patient(id=ids["patient"], identifier="M", family_name="F", given_name="G"),
            User(
                id=ids["doc"],
                username="d",
                display_name="d",
                role=Role.physician,
                password_hash="x",
            ),
            User(
                id=ids["nurse"], username="n", display_name="n", role=Role.nurse, password_hash="x"
            ),
        ]
    )
    await db.commit()
    return ids


async def test_database_itself_refuses_overlapping_robot_bookings(db_url: str) -> None:
    """The backstop beneath the API's check: exclusion constraint or trigger."""
    engine = make_engine(db_url)
    t0 = datetime(2027, 5, 1, 9, tzinfo=UTC)
    try:
        async with make_sessionmaker(engine)() as db:
            ids = await _people(db)

            def appt(start: datetime, minutes: int, status: str = "booked") -> Appointment:
                return Appointment(
                    robot_id=ids["robot"],
                    patient_id=ids["patient"],
                    practitioner_id=ids["doc"],
                    nurse_id=ids["nurse"],
                    starts_at=start,
                    ends_at=start + timedelta(minutes=minutes),
                    status=status,
                )

            db.add(appt(t0, 30))
            await db.commit()
            db.add(appt(t0 + timedelta(minutes=29), 30))
            with pytest.raises(IntegrityError):
                await db.commit()
            await db.rollback()
            db.add(appt(t0 + timedelta(minutes=30), 30))  # adjacent: fine
            db.add(appt(t0 + timedelta(minutes=10), 5, status="cancelled"))  # released: fine
            await db.commit()
            moved = appt(t0 + timedelta(hours=3), 30)
            db.add(moved)
            await db.commit()
            moved.starts_at = t0 + timedelta(minutes=15)  # an UPDATE into a taken slot
            moved.ends_at = t0 + timedelta(minutes=45)
            with pytest.raises(IntegrityError):
                await db.commit()
    finally:
        await engine.dispose()


async def test_naive_datetimes_are_refused(db_url: str) -> None:
    engine = make_engine(db_url)
    try:
        async with make_sessionmaker(engine)() as db:
            ids = await _people(db)
            db.add(
                Appointment(
                    robot_id=ids["robot"],
                    patient_id=ids["patient"],
                    practitioner_id=ids["doc"],
                    nurse_id=ids["nurse"],
                    starts_at=datetime(2027, 1, 1, 9),
                    ends_at=datetime(2027, 1, 1, 10),
                )
            )
            with pytest.raises(Exception, match="naive datetime"):
                await db.commit()
    finally:
        await engine.dispose()


async def test_timestamps_come_back_as_utc(db_url: str) -> None:
    engine = make_engine(db_url)
    try:
        async with make_sessionmaker(engine)() as db:
            ids = await _people(db)
            cet = datetime(2027, 1, 1, 10, tzinfo=UTC).astimezone(ZoneInfo("Europe/Berlin"))
            a = Appointment(
                robot_id=ids["robot"],
                patient_id=ids["patient"],
                practitioner_id=ids["doc"],
                nurse_id=ids["nurse"],
                starts_at=cet,
                ends_at=cet + timedelta(hours=1),
            )
            db.add(a)
            await db.commit()
            appointment_id = a.id
            db.expunge_all()
            fresh = await db.get(Appointment, appointment_id)
            assert fresh is not None
            assert fresh.starts_at == datetime(2027, 1, 1, 10, tzinfo=UTC)
            assert fresh.starts_at.utcoffset() == timedelta(0)
    finally:
        await engine.dispose()
