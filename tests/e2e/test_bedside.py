"""The bedside confirmation of the right patient through the real processes (issue 16), and
the robot's health endpoint polled during a visit.

Three robots: one shown another patient's wristband (stopped before capture, refused and
audited by the server), one shown the patient's (its MRN, checked by the server: the visit
records ``qr`` by the booking's nurse), one unattended (no code in view: recorded as not
confirmed), whose ``--health`` endpoint is polled from its agenda to its upload."""

from __future__ import annotations

import json
import re
import sqlite3
import time
import uuid
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.e2e.hospital import DOCTOR_PW, Hospital

pytestmark = pytest.mark.slow
STATES = ["idle", "travelling", "positioning", "in-visit", "uploading"]


def _health_url(h: Hospital, name: str, proc: Any, limit: float = 120) -> str:
    """The health endpoint a robot bound (``--health 127.0.0.1:0``), from its log line."""
    end = time.monotonic() + limit
    while proc.poll() is None and time.monotonic() < end:
        found = re.search(r"health: (http://127\.0\.0\.1:\d+/health)", h.log(name))
        if found:
            return found.group(1)
        time.sleep(0.05)
    raise AssertionError(f"{name} logged no health endpoint: {h.log(name)[-1500:]}")


def _poll(url: str, proc: Any, limit: float = 180) -> list[dict[str, Any]]:
    """GET ``url`` every 0.1 s until the process ends: the distinct answers in order."""
    seen: list[dict[str, Any]] = []
    end = time.monotonic() + limit
    while proc.poll() is None and time.monotonic() < end:
        try:
            got = httpx.get(url, timeout=2)
        except httpx.HTTPError:
            time.sleep(0.1)
            continue
        assert got.status_code == 200 and got.headers["content-type"] == "application/json"
        body = got.json()
        if not seen or body != seen[-1]:
            seen.append(body)
        time.sleep(0.1)
    return seen


@pytest.mark.parametrize("backend", ["sqlite"])
def test_wristband_confirmed_refused_unattended_and_health(tmp_path: Path, db_url: str) -> None:
    h = Hospital(tmp_path, database_url=db_url)
    try:
        h.setup(robots=3)
        other = h.js("admin", "patient", "add", "MRN-E2E-2", "--family", "Roe", "--given",
                     "Rick", "--workdir", str(h.workdir))["id"]  # fmt: skip
        h.start_admin()
        h.start_server()
        doctor = _doctor(h)

        # another patient's wristband: the visit stops before capture; the server audits it
        wrong = h.book(1)
        h.start_robot(1, env={"TELEMED_ROBOT_SIM_WRISTBAND": f"urn:uuid:{other}"})
        h.robot_result(1, exit_code=5)
        log = h.log("robot-1")
        assert "another patient than the booking's" in log and "nothing was captured" in log
        assert "wrong-patient" in log and "visit opened" not in log
        with sqlite3.connect(tmp_path / "robot-1" / "spool" / "spool.sqlite3") as spool:
            assert spool.execute("SELECT COUNT(*) FROM units").fetchone()[0] == 0
        with sqlite3.connect(tmp_path / "telemed.db") as db:  # the db_url fixture's file
            visits = db.execute("SELECT appointment_id FROM encounter").fetchall()
            assert all(uuid.UUID(a) != uuid.UUID(wrong) for (a,) in visits)
            refused = [
                (uuid.UUID(p), json.loads(d))
                for p, d in db.execute(
                    "SELECT patient_id, detail FROM audit_event WHERE entity_type = 'Encounter'"
                    " AND outcome = 'denied' AND patient_id IS NOT NULL"
                )
            ]
        assert (uuid.UUID(h.ids["patient"]), {"appointment_id": wrong,
                                              "reason": "wrong-patient"}) in refused  # fmt: skip

        # the patient's MRN in view (robot 0) and nobody at the bedside (robot 2, polled)
        h.book(0)
        # travelling (after its start-up: over 12 s on a loaded host) until the booking starts
        h.book(2, start_in_s=30)
        h.start_robot(0, seconds=3, env={"TELEMED_ROBOT_SIM_WRISTBAND": "MRN-E2E-1"})
        unattended = h.start_robot(2, seconds=3, extra=("--health", "127.0.0.1:0"))
        seen = _poll(_health_url(h, "robot-2", unattended), unattended)
        confirmed, alone = h.robot_result(0), h.robot_result(2)
        assert confirmed["complete"] and confirmed["bedside"] == "qr", confirmed
        assert alone["complete"] and alone["bedside"] == "none", alone
        assert "bedside: wristband read (mrn code): server" in h.log("robot-0")
        assert "bedside: the server confirmed the wristband" in h.log("robot-0")
        assert "bedside: no wristband code in view" in h.log("robot-2")

        shown = _visit(h, doctor, confirmed["visit"])["bedside"]
        assert shown["method"] == "qr" and shown["confirmed_by"] == h.ids["nurse"]
        assert shown["confirmed_at"] is not None
        assert _visit(h, doctor, alone["visit"])["bedside"] == {
            "method": "none", "confirmed_by": None, "confirmed_at": None,
        }  # fmt: skip

        # the health endpoint: the states in order, the visit's id, the spool, no PHI
        states = [s["state"] for s in seen]
        order = [STATES.index(s) for s in dict.fromkeys(states)]
        assert order == sorted(order), states
        assert {"travelling", "positioning", "in-visit", "uploading"} <= set(states), states
        during = [s for s in seen if s["state"] == "in-visit"]
        assert any(s["visit"] == alone["visit"] and s["link"]["connected"] for s in during)
        assert any(s["spool"]["bytes"] > 0 and s["spool"]["units_pending"] > 0 for s in during)
        assert all(s["spool"]["near_full"] is False for s in seen)
        assert all(s["visit"] is None for s in seen if s["state"] == "travelling")
        text = json.dumps(seen)
        for phi in ("Doe", "Jane", "MRN-E2E", h.ids["patient"], h.ids["patient"].replace("-", "")):
            assert phi not in text
        for name in ("robot-0", "robot-1", "robot-2", "server"):  # codes stay out of logs too
            assert "MRN-E2E" not in h.log(name) and other not in h.log(name)
    finally:
        h.stop()


def _doctor(h: Hospital) -> dict[str, str]:
    token = httpx.post(h.admin_url + "/auth/token", verify=h.tls(), data={
        "grant_type": "password", "username": "dr.e2e", "password": DOCTOR_PW,
    }).json()["access_token"]  # fmt: skip
    return {"Authorization": f"Bearer {token}"}


def _visit(h: Hospital, headers: dict[str, str], visit: str) -> dict[str, Any]:
    got = httpx.get(f"{h.server_url}/visits/{visit}", headers=headers, verify=h.tls())
    assert got.status_code == 200, got.text
    return dict(got.json()["visit"])
