"""Timestamps outside the supported range are refused with a clear ValueError, on both
databases, and SQL parameters (clinical values) never reach an error message or a log
(issue 13: an out-of-range datetime gave a 500 and the log held the SQL parameters)."""

from __future__ import annotations

import logging
import uuid
from datetime import UTC, datetime, timedelta, timezone

import pytest
from sqlalchemy.exc import IntegrityError, StatementError

from shared.db import Patient
from shared.db.engine import make_engine, make_sessionmaker

OUTSIDE = [
    datetime(1, 1, 1, 0, 30, tzinfo=timezone(timedelta(hours=1))),  # year 0 in UTC
    datetime(9999, 12, 31, 23, 30, tzinfo=timezone(timedelta(hours=-1))),  # year 10000
    datetime(1899, 12, 31, 23, 59, 59, tzinfo=UTC),
    datetime(2201, 1, 1, tzinfo=UTC),
]
EDGES = [
    datetime(1900, 1, 1, tzinfo=UTC),
    datetime(2200, 12, 31, 23, 59, 59, 999999, tzinfo=UTC),
    datetime(1899, 12, 31, 23, 30, tzinfo=timezone(timedelta(hours=-1))),  # 1900 in UTC
]


def _patient(created_at: datetime) -> Patient:
    return Patient(
        identifier=f"MRN-{uuid.uuid4().hex[:8]}",
        family_name="Family",
        given_name="Given",
        created_at=created_at,
        updated_at=created_at,
    )


@pytest.mark.parametrize("moment", OUTSIDE, ids=[m.isoformat() for m in OUTSIDE])
async def test_out_of_range_timestamps_are_refused_with_a_clear_error(
    db_url: str, moment: datetime
) -> None:
    engine = make_engine(db_url)
    try:
        async with make_sessionmaker(engine)() as db:
            db.add(_patient(moment))
            with pytest.raises(StatementError) as info:
                await db.commit()
        assert isinstance(info.value.orig, ValueError), repr(info.value.orig)
        assert "outside the supported range" in str(info.value.orig)
        assert "1900" in str(info.value.orig) and "2200" in str(info.value.orig)
    finally:
        await engine.dispose()


async def test_the_range_edges_round_trip(db_url: str) -> None:
    engine = make_engine(db_url)
    try:
        async with make_sessionmaker(engine)() as db:
            rows = [_patient(m) for m in EDGES]
            db.add_all(rows)
            await db.commit()
            ids = [r.id for r in rows]
            db.expunge_all()
            for moment, row_id in zip(EDGES, ids, strict=True):
                fresh = await db.get(Patient, row_id)
                assert fresh is not None and fresh.created_at == moment
    finally:
        await engine.dispose()


async def test_sql_parameters_never_reach_errors_or_logs(
    db_url: str, caplog: pytest.LogCaptureFixture
) -> None:
    secret = f"Zyxwvut{uuid.uuid4().hex[:6]}"  # a patient's name: must stay out of logs
    engine = make_engine(db_url, echo=True)  # echo: every statement is logged
    error = ""
    try:
        with caplog.at_level(logging.INFO, logger="sqlalchemy.engine"):
            async with make_sessionmaker(engine)() as db:
                for _ in range(2):
                    db.add(Patient(identifier="MRN-dup", family_name=secret, given_name="G"))
                    try:
                        await db.commit()
                    except IntegrityError as exc:
                        error = str(exc)
                        await db.rollback()
        assert "MRN-dup" not in error and secret not in error
        assert "hidden" in error
        assert any("INSERT INTO patient" in r.getMessage() for r in caplog.records)
        assert not any(secret in r.getMessage() for r in caplog.records)
    finally:
        await engine.dispose()
