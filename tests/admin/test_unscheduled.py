"""Unscheduled encounters of mobile units (issue 16): the on-call roster, a robot opening a
visit with no booking for the physician on call (the patient by MRN, or registered unknown),
who may see it, and the merge of the unknown patient into the real record."""

from __future__ import annotations

import uuid
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from admin.config import AdminSettings
from robot_client.agenda import AdminLink
from shared.db import AuditEvent, SensorReading
from shared.db.audit import AuditAction
from shared.db.engine import make_engine, make_sessionmaker
from shared.errors import ConflictError, RuleViolation
from tests.admin.world import T0, World, ok

PROBLEM = "application/problem+json"


def _now() -> datetime:
    return datetime.now(UTC)


async def _on_call(
    client: httpx.AsyncClient, w: World, who: str, start: datetime | None = None, hours: float = 8
) -> Any:
    start = start or _now() - timedelta(minutes=5)
    body = {
        "user_id": w[who],
        "starts_at": start.isoformat(),
        "ends_at": (start + timedelta(hours=hours)).isoformat(),
    }
    return await ok(await client.post("/on-call", headers=w.headers["admin"], json=body), 201)


async def _open(
    client: httpx.AsyncClient, w: World, robot: str = "robot1", **body: Any
) -> httpx.Response:
    return await client.post("/unscheduled-encounters", headers=w.headers[robot], json=body)


def _refused(resp: httpx.Response, status: int, words: str) -> dict[str, Any]:
    assert resp.status_code == status, resp.text
    assert resp.headers["content-type"] == PROBLEM
    problem: dict[str, Any] = resp.json()
    assert problem["status"] == status and words in problem["detail"], problem
    return problem


async def _audit(settings: AdminSettings, **where: Any) -> list[AuditEvent]:
    engine = make_engine(settings.resolved_database_url)
    try:
        async with make_sessionmaker(engine)() as db:
            query = select(AuditEvent).order_by(AuditEvent.seq)
            for name, value in where.items():
                query = query.where(getattr(AuditEvent, name) == value)
            return list((await db.scalars(query)).all())
    finally:
        await engine.dispose()


async def test_roster_rules(client: httpx.AsyncClient, world: World) -> None:
    w = world
    shift = await _on_call(client, w, "doc3")
    assert shift["role"] == "physician" and shift["user_id"] == w["doc3"]
    for who in ("admin", "robot1"):  # an admin or a robot is never on call
        resp = await client.post(
            "/on-call",
            headers=w.headers["admin"],
            json={"user_id": w[who], "starts_at": T0.isoformat(), "ends_at": "2027-03-02T09:00Z"},
        )
        _refused(resp, 422, "physician or nurse")
    resp = await client.post(
        "/on-call",
        headers=w.headers["admin"],
        json={"user_id": w["doc1"], "starts_at": T0.isoformat(), "ends_at": T0.isoformat()},
    )
    assert resp.status_code == 422 and resp.headers["content-type"] == PROBLEM  # empty shift
    now = {"at": _now().isoformat()}
    listed = await ok(await client.get("/on-call", headers=w.headers["nurse1"], params=now))
    assert [s["id"] for s in listed["items"]] == [shift["id"]]
    later = {"at": (_now() + timedelta(days=2)).isoformat()}
    assert (await ok(await client.get("/on-call", headers=w.headers["admin"], params=later)))[
        "items"
    ] == []
    await ok(await client.delete(f"/on-call/{shift['id']}", headers=w.headers["admin"]), 204)
    _refused(
        await client.delete(f"/on-call/{shift['id']}", headers=w.headers["admin"]),
        404,
        "no such on-call shift",
    )
    assert (await ok(await client.get("/on-call", headers=w.headers["admin"], params=now)))[
        "items"
    ] == []


async def test_nobody_on_call_is_refused(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    w = world
    _refused(await _open(client, w), 409, "no physician is on call")
    await _on_call(client, w, "doc3", start=_now() - timedelta(hours=10))  # ended 2 h ago
    await _on_call(client, w, "doc2", start=_now() + timedelta(hours=1))  # not yet
    _refused(await _open(client, w), 409, "no physician is on call")
    await _on_call(client, w, "doc3")
    _refused(await _open(client, w), 409, "no nurse is on call")
    await _on_call(client, w, "nurse2")
    _refused(await _open(client, w, patient_identifier="MRN-none"), 422, "patient_identifier")
    # staff cannot open one: the robot does (refusal audited as denied)
    _refused(await _open(client, w, robot="doc3"), 403, "robot")
    denied = await _audit(settings, entity_type="Appointment", outcome="denied")
    assert [e.actor_id for e in denied] == [uuid.UUID(w["doc3"])]
    # nothing was booked or registered by the refusals
    agenda = await ok(await client.get(f"/robots/{w['robot1']}/agenda", headers=w.headers["admin"]))
    assert [a["id"] for a in agenda["items"]] == [w["a1"]]
    patients = await ok(await client.get("/patients", headers=w.headers["admin"]))
    assert sorted(p["identifier"] for p in patients["items"]) == ["MRN-p1", "MRN-p2", "MRN-p3"]


async def test_identified_on_the_spot(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    w = world
    await _on_call(client, w, "doc3")
    await _on_call(client, w, "nurse2")
    # doc3 is not on p3's care team yet: p3 is hidden from them
    assert (await client.get(f"/patients/{w['p3']}", headers=w.headers["doc3"])).status_code == 403
    opened = await ok(await _open(client, w, patient_identifier="MRN-p3"), 201)
    assert opened["patient_id"] == w["p3"] and not opened["patient_unknown"]
    assert opened["patient_identifier"] == "MRN-p3"
    assert (opened["robot_id"], opened["practitioner_id"], opened["nurse_id"]) == (
        w["robot1"],
        w["doc3"],
        w["nurse2"],
    )
    assert opened["status"] == "booked" and opened["description"] == "unscheduled encounter"
    assert opened["starts_at"] < opened["ends_at"]
    # the robot finds it in its agenda, as any booking
    agenda = await ok(
        await client.get(
            f"/robots/{w['robot1']}/agenda",
            headers=w.headers["robot1"],
            params={"from": _now().isoformat()},
        )
    )
    assert opened["id"] in [a["id"] for a in agenda["items"]]
    # the physician on call joined the care team: sees the patient and the booking
    await ok(await client.get(f"/patients/{w['p3']}", headers=w.headers["doc3"]))
    await ok(await client.get(f"/appointments/{opened['id']}", headers=w.headers["doc3"]))
    team = await ok(await client.get(f"/patients/{w['p3']}/care-team", headers=w.headers["admin"]))
    assert [m["practitioner_id"] for m in team] == [w["doc3"]]
    # a physician neither on call nor treating p3 does not
    resp = await client.get(f"/appointments/{opened['id']}", headers=w.headers["doc2"])
    assert resp.status_code == 404 and resp.headers["content-type"] == PROBLEM
    # the robot is booked now: a second unscheduled encounter collides
    _refused(await _open(client, w), 409, "already booked")
    created = await _audit(
        settings, entity_type="Appointment", entity_id=opened["id"], action=AuditAction.create
    )
    assert len(created) == 1
    assert created[0].actor_kind == "robot" and created[0].patient_id == uuid.UUID(w["p3"])
    assert created[0].detail is not None and created[0].detail["unscheduled"] is True
    team_entries = await _audit(settings, entity_type="CareTeam", patient_id=uuid.UUID(w["p3"]))
    assert [e.detail for e in team_entries if e.action == "C"] == [{"on_call": True}]


async def _visit_of(client: httpx.AsyncClient, w: World, opened: dict[str, Any]) -> str:
    """The visit of an unscheduled booking, as the file server records it when the robot
    opens it (here through the admin's own route)."""
    visit = await ok(
        await client.post(
            "/visits",
            headers=w.headers["admin"],
            json={
                "appointment_id": opened["id"],
                "robot_id": opened["robot_id"],
                "patient_id": opened["patient_id"],
                "practitioner_id": opened["practitioner_id"],
                "nurse_id": opened["nurse_id"],
                "period_start": opened["starts_at"],
                "status": "completed",
            },
        ),
        201,
    )
    return str(visit["id"])


async def test_unknown_patient_and_who_sees_the_visit(
    client: httpx.AsyncClient, world: World
) -> None:
    w = world
    await _on_call(client, w, "doc3")
    await _on_call(client, w, "nurse2")
    opened = await ok(await _open(client, w, minutes=30), 201)
    assert opened["patient_unknown"] is True
    assert opened["patient_identifier"].startswith("unknown-")
    patient = await ok(
        await client.get(f"/patients/{opened['patient_id']}", headers=w.headers["doc3"])
    )
    assert patient["unknown"] is True and patient["identifier"] == opened["patient_identifier"]
    assert patient["birth_date"] is None and patient["gender"] == "unknown"  # nothing invented
    assert patient["merged_into_id"] is None and patient["active"] is True
    visit = await _visit_of(client, w, opened)
    read = await ok(await client.get(f"/visits/{visit}", headers=w.headers["doc3"]))
    assert read["practitioner_id"] == w["doc3"]
    listed = await ok(await client.get("/visits", headers=w.headers["doc3"]))
    assert visit in [v["id"] for v in listed["items"]]
    for other in ("doc1", "doc2"):  # not on call: neither the visit nor the patient
        resp = await client.get(f"/visits/{visit}", headers=w.headers[other])
        assert resp.status_code == 403, resp.text  # a physician outside the care team
        assert resp.headers["content-type"] == PROBLEM
        listed = await ok(await client.get("/visits", headers=w.headers[other]))
        assert visit not in [v["id"] for v in listed["items"]]
        resp = await client.get(f"/patients/{opened['patient_id']}", headers=w.headers[other])
        assert resp.status_code == 403


async def _sensor_reading(settings: AdminSettings, patient: str, visit: str) -> None:
    engine = make_engine(settings.resolved_database_url)
    try:
        async with make_sessionmaker(engine)() as db:
            db.add(
                SensorReading(
                    patient_id=uuid.UUID(patient),
                    encounter_id=uuid.UUID(visit),
                    measured_at=_now(),
                    code="heart-rate",
                    value=88.0,
                    unit="/min",
                )
            )
            await db.commit()
    finally:
        await engine.dispose()


async def _readings(settings: AdminSettings, patient: str) -> int:
    engine = make_engine(settings.resolved_database_url)
    try:
        async with make_sessionmaker(engine)() as db:
            rows = await db.scalars(
                select(SensorReading).where(SensorReading.patient_id == uuid.UUID(patient))
            )
            return len(rows.all())
    finally:
        await engine.dispose()


async def test_merge_unknown_into_the_real_record(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    w = world
    admin = w.headers["admin"]
    await _on_call(client, w, "doc3")
    await _on_call(client, w, "nurse2")
    opened = await ok(await _open(client, w), 201)
    unknown = opened["patient_id"]
    visit = await _visit_of(client, w, opened)
    wound = {"measured_at": _now().isoformat(), "area_mm2": 321.0, "method": "test"}
    distance = {"measured_at": _now().isoformat(), "distance_mm": 600.0, "method": "test"}
    await ok(
        await client.post(
            f"/visits/{visit}/wound-measurements", headers=w.headers["robot1"], json=wound
        ),
        201,
    )
    await ok(
        await client.post(
            f"/visits/{visit}/distance-measurements", headers=w.headers["robot1"], json=distance
        ),
        201,
    )
    await _sensor_reading(settings, unknown, visit)

    async def merge(source: str, target: str, who: str = "admin") -> httpx.Response:
        return await client.post(
            f"/patients/{source}/merge", headers=w.headers[who], json={"target_id": target}
        )

    # refusals: not a robot's, not the on-call physician's (admins manage records)
    for who in ("robot1", "doc3", "nurse2"):
        _refused(await merge(unknown, w["p1"], who), 403, "admin")
    _refused(await merge(unknown, unknown), 422, "itself")
    _refused(await merge(w["p2"], w["p1"]), 422, "registered as unknown")  # identified source
    _refused(await merge(str(uuid.uuid4()), w["p1"]), 404, "no such patient")
    _refused(await merge(unknown, str(uuid.uuid4())), 422, "target_id")
    # into another unknown patient: refused (a second unknown, on robot2)
    other = await ok(await _open(client, w, robot="robot2"), 201)
    _refused(await merge(unknown, other["patient_id"]), 422, "identified patient")
    # a visit in progress: its live readings would still arrive under the unknown record
    await ok(await client.patch(f"/visits/{visit}", headers=admin, json={"status": "in-progress"}))
    _refused(await merge(unknown, w["p1"]), 409, "in progress")
    await ok(await client.patch(f"/visits/{visit}", headers=admin, json={"status": "completed"}))
    before = await _audit(settings)

    merged = await ok(await merge(unknown, w["p1"]))
    assert merged["merged_from"] == unknown and merged["patient"]["id"] == w["p1"]
    assert merged["moved"] == {
        "appointment": 1,
        "encounter": 1,
        "sensor_reading": 1,
        "radiology_instance": 0,
    }
    # the rows moved: the visit (its measurements with it), the booking, the readings
    visits = await ok(await client.get(f"/patients/{w['p1']}/visits", headers=admin))
    assert visit in [v["id"] for v in visits["items"]]
    appt = await ok(await client.get(f"/appointments/{opened['id']}", headers=admin))
    assert appt["patient_id"] == w["p1"]
    assert await _readings(settings, w["p1"]) == 1 and await _readings(settings, unknown) == 0
    # doc1 treats p1: now sees the ambulance visit and its measurements
    wounds = await ok(
        await client.get(f"/visits/{visit}/wound-measurements", headers=w.headers["doc1"])
    )
    assert [m["area_mm2"] for m in wounds] == [321.0]
    dists = await ok(
        await client.get(f"/visits/{visit}/distance-measurements", headers=w.headers["doc1"])
    )
    assert [m["distance_mm"] for m in dists] == [600.0]
    # the physician on call still sees the visit they took
    await ok(await client.get(f"/visits/{visit}", headers=w.headers["doc3"]))
    # the unknown record is a tombstone naming the target
    tomb = await ok(await client.get(f"/patients/{unknown}", headers=admin))
    assert tomb["active"] is False and tomb["merged_into_id"] == w["p1"]
    assert tomb["merged_at"] is not None and tomb["unknown"] is True
    left = await ok(await client.get(f"/patients/{unknown}/visits", headers=admin))
    assert left["items"] == []
    # audited: one update of each record, naming the other
    after = [e for e in await _audit(settings) if e.seq > before[-1].seq]
    updates = [
        (str(e.patient_id), e.detail)
        for e in after
        if e.entity_type == "Patient" and e.action == "U"
    ]
    assert updates == [
        (unknown, {"merged_into": w["p1"], "moved": merged["moved"]}),
        (w["p1"], {"merged_from": unknown, "moved": merged["moved"]}),
    ]
    # merged once: again is a conflict; the tombstone is not revived by a PATCH
    _refused(await merge(unknown, w["p2"]), 409, "merged into")
    revive = await client.patch(f"/patients/{unknown}", headers=admin, json={"active": True})
    _refused(revive, 409, "merged into")
    assert (await ok(await client.get(f"/patients/{unknown}", headers=admin)))["active"] is False
    # the target, identified, is never merged itself
    _refused(await merge(w["p1"], w["p2"]), 422, "registered as unknown")


class _Creds:
    """The robot's credentials, as far as :class:`AdminLink` reads them."""

    def __init__(self, robot_id: str, serial: str, secret: str) -> None:
        self.robot_id = uuid.UUID(robot_id)
        self.serial_number = serial
        self.client_secret = secret

    def ssl_context(self) -> bool:
        return False


@pytest.fixture
async def robot_link(client: httpx.AsyncClient, world: World) -> Any:
    link = AdminLink(_Creds(world["robot1"], "ROBOT1", world.robot_secrets["robot1"]), "http://x")  # type: ignore[arg-type]
    await link.client.aclose()
    link.client = client  # the robot's calls go to the in-process admin service
    return link


async def test_robot_link_opens_and_reads_refusals(
    client: httpx.AsyncClient, world: World, robot_link: AdminLink
) -> None:
    """The robot's own call (``telemed robot run --once --unscheduled``'s): refusals come
    back as this project's errors, with the problem's detail; the booking in the agenda's
    shape."""
    w = world
    with pytest.raises(ConflictError, match="no physician is on call"):
        await robot_link.open_unscheduled()
    await _on_call(client, w, "doc3")
    await _on_call(client, w, "nurse2")
    with pytest.raises(RuleViolation, match="patient_identifier"):
        await robot_link.open_unscheduled("MRN-nobody")
    opened = await robot_link.open_unscheduled("MRN-p2", minutes=15)
    assert opened["patient_id"] == w["p2"] and opened["practitioner_id"] == w["doc3"]
    agenda = await robot_link.agenda()
    assert [a["id"] for a in agenda if a["starts_at"] == opened["starts_at"]] == [opened["id"]]
    first = min(agenda, key=lambda a: a["starts_at"])
    assert first["id"] == opened["id"]  # the next booking the daemon takes
