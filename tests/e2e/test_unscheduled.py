"""A mobile unit's unscheduled encounter (issue 16), through the real commands: the robot has
no booking; `telemed robot run --once --unscheduled` opens one for the physician on call
(`telemed admin oncall set`), the patient registered as unknown, and runs it as a booked
visit: the server holds it whole for that physician (the manifests equal). `telemed admin
patient merge` then moves the visit to the identified patient."""

from __future__ import annotations

import datetime as dt
import sqlite3
import uuid
from pathlib import Path

import pytest

from tests.e2e.hospital import FMT, Hospital, frames

pytestmark = pytest.mark.slow


@pytest.mark.parametrize("backend", ["sqlite"])
def test_unscheduled_encounter_for_the_physician_on_call(tmp_path: Path, db_url: str) -> None:
    h = Hospital(tmp_path, database_url=db_url)
    w = ("--workdir", str(h.workdir))
    try:
        h.setup(robots=1)
        until = (dt.datetime.now(dt.UTC) + dt.timedelta(hours=8)).strftime(FMT)
        for who in ("doctor", "nurse"):
            shift = h.js("admin", "oncall", "set", h.ids[who], "--until", until, *w)
            assert shift["user_id"] == h.ids[who]
        h.start_admin()
        h.start_server()
        assert h.js("admin", "robot", "agenda", h.ids["robots"][0]["id"], *w)["items"] == []
        h.start_robot(0, seconds=3, extra=("--unscheduled",))
        result = h.robot_result(0)
        assert result["complete"] and result["frames_captured"] == result["frames_acknowledged"]
        assert result["unscheduled"]["patient_unknown"] is True
        server, robot = h.manifests(result["visit"])
        assert frames(server) == frames(robot)
        assert {f"camera-{i}" for i in range(1, 5)} <= set(frames(server))
        with sqlite3.connect(tmp_path / "telemed.db") as db:  # the db_url fixture's file
            visit = db.execute(
                "SELECT e.appointment_id, e.practitioner_id, e.nurse_id, e.status, e.patient_id,"
                " p.identifier, p.unknown FROM encounter e JOIN patient p ON p.id = e.patient_id"
                " WHERE e.id = ?",
                (uuid.UUID(result["visit"]).hex,),
            ).fetchone()
        appt, doctor, nurse, status, unknown, identifier, flagged = visit
        assert uuid.UUID(appt) == uuid.UUID(result["unscheduled"]["appointment"])
        assert (uuid.UUID(doctor), uuid.UUID(nurse)) == (
            uuid.UUID(h.ids["doctor"]),
            uuid.UUID(h.ids["nurse"]),
        )
        assert status == "completed" and identifier.startswith("unknown-") and flagged == 1
        merged = h.js("admin", "patient", "merge", str(uuid.UUID(unknown)), h.ids["patient"], *w)
        assert merged["moved"]["encounter"] == 1 and merged["moved"]["appointment"] == 1
        with sqlite3.connect(tmp_path / "telemed.db") as db:
            (patient,) = db.execute(
                "SELECT patient_id FROM encounter WHERE id = ?", (uuid.UUID(result["visit"]).hex,)
            ).fetchone()
        assert uuid.UUID(patient) == uuid.UUID(h.ids["patient"])
    finally:
        h.stop()
