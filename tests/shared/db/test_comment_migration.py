"""Migration 0005 moves each visit's comments into the append-only history and back.

Issue 13: the comments lived in one overwritable column of ``encounter``.
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime

import sqlalchemy as sa

from shared.db import Robot, Role, User
from shared.db.base import UTCDateTime
from shared.db.engine import make_engine, make_sessionmaker
from shared.db.migrate import downgrade, upgrade

ENCOUNTER = sa.table(
    "encounter",
    sa.column("id", sa.Uuid()),
    sa.column("robot_id", sa.Uuid()),
    sa.column("patient_id", sa.Uuid()),
    sa.column("practitioner_id", sa.Uuid()),
    sa.column("nurse_id", sa.Uuid()),
    sa.column("status", sa.String()),
    sa.column("period_start", UTCDateTime()),
    sa.column("comments", sa.Text()),
    sa.column("created_at", UTCDateTime()),
    sa.column("updated_at", UTCDateTime()),
)
#: The patient table as 0004 left it (the model has grown columns since: 0011).
PATIENT = sa.table(
    "patient",
    sa.column("id", sa.Uuid()),
    sa.column("identifier", sa.String()),
    sa.column("family_name", sa.String()),
    sa.column("given_name", sa.String()),
    sa.column("gender", sa.String()),
    sa.column("active", sa.Boolean()),
    sa.column("created_at", UTCDateTime()),
    sa.column("updated_at", UTCDateTime()),
)
WHEN = datetime(2027, 4, 1, 10, tzinfo=UTC)


async def test_0005_keeps_existing_comments_as_their_first_version(db_url: str) -> None:
    await downgrade(db_url, "0004")
    ids = {k: uuid.uuid4() for k in ("robot", "patient", "doc", "nurse", "v1", "v2")}
    engine = make_engine(db_url)
    try:
        async with make_sessionmaker(engine)() as db:
            db.add_all(
                [
                    Robot(
                        id=ids["robot"],
                        serial_number="R",
                        display_name="r",
                        secret_hash="x",
                        device_key_sealed=b"x",
                    ),
                    User(
                        id=ids["doc"],
                        username="d",
                        display_name="d",
                        role=Role.physician,
                        password_hash="x",
                    ),
                    User(
                        id=ids["nurse"],
                        username="n",
                        display_name="n",
                        role=Role.nurse,
                        password_hash="x",
                    ),
                ]
            )
            await db.flush()
            await db.execute(
                PATIENT.insert().values(
                    id=ids["patient"],
                    identifier="M",
                    family_name="F",
                    given_name="G",
                    gender="unknown",
                    active=True,
                    created_at=WHEN,
                    updated_at=WHEN,
                )
            )
            for visit, note in (("v1", "wound edges closing"), ("v2", None)):
                await db.execute(
                    ENCOUNTER.insert().values(
                        id=ids[visit],
                        robot_id=ids["robot"],
                        patient_id=ids["patient"],
                        practitioner_id=ids["doc"],
                        nurse_id=ids["nurse"],
                        status="completed",
                        period_start=WHEN,
                        comments=note,
                        created_at=WHEN,
                        updated_at=WHEN,
                    )
                )
            await db.commit()
        await upgrade(db_url, "0005")
        async with engine.connect() as conn:
            rows = (
                await conn.execute(
                    sa.text(
                        "SELECT encounter_id, version, author_id, body, break_glass "
                        "FROM encounter_comment"
                    )
                )
            ).all()
            assert len(rows) == 1
            encounter_id, version, author_id, body, flagged = rows[0]
            assert uuid.UUID(str(encounter_id)) == ids["v1"]
            assert (version, body, bool(flagged)) == (1, "wound edges closing", False)
            assert uuid.UUID(str(author_id)) == ids["doc"]  # the visit's physician
            columns = await conn.run_sync(
                lambda c: {col["name"] for col in sa.inspect(c).get_columns("encounter")}
            )
            assert "comments" not in columns
        await downgrade(db_url, "0004")
        async with engine.connect() as conn:
            back = dict((await conn.execute(sa.select(ENCOUNTER.c.id, ENCOUNTER.c.comments))).all())
            assert back == {ids["v1"]: "wound edges closing", ids["v2"]: None}
    finally:
        await engine.dispose()
