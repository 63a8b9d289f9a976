"""``GET /visits/{id}/compare``: both visits' measurements side by side (distance and
interval, wound area, infection grade), the change, the healing progress (PAR, predicted
healing day) and each camera's pair of frames; access and audit as every records route."""

from __future__ import annotations

import uuid
from datetime import timedelta

import pytest
from sqlalchemy import select

from shared.db import AuditEvent, DistanceMeasurement, Encounter, WoundMeasurement
from shared.records.comparison import area_history
from tests.admin.world import T0
from tests.file_server.test_records_api import FIRST_INDEX, STREAM, Server, coded, server

__all__ = ["coded", "server"]  # the stored visit's fixtures

pytestmark = pytest.mark.parametrize("backend", ["sqlite"])


async def _earlier_wound(s: Server) -> str:
    before = uuid.UUID(s.earlier["with_media"])
    async with s.ctx.sessions() as db:
        db.add(
            WoundMeasurement(
                encounter_id=before,
                measured_at=T0 - timedelta(days=14),
                area_mm2=600.0,
                infection_grade=2,
                method="seg-v1",
            )
        )
        db.add(
            DistanceMeasurement(
                encounter_id=before,
                measured_at=T0 - timedelta(days=14),
                distance_mm=298.0,
                interval_low_mm=297.0,
                interval_high_mm=299.0,
                confidence=0.99,
                method="laser-4cam",
            )
        )
        await db.commit()  # fmt: skip
    return str(before)


async def test_current_beside_previous(server: Server) -> None:
    s, v1 = server, server.world["v1"]
    before = await _earlier_wound(s)
    r = await s.http.get(f"/visits/{v1}/compare", headers=s.h("doc1"))
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["current"]["visit"] == v1 and got["previous"]["visit"] == before
    assert got["current"]["distance_summary"]["distance_mm"] == 301.5
    assert got["current"]["distance_summary"]["interval_mm"] == [300.9, 302.1]
    assert got["previous"]["distance_summary"]["interval_mm"] == [297.0, 299.0]
    area = got["change"]["area_mm2"]
    assert (area["current"], area["previous"], area["change"]) == (412.0, 600.0, -188.0)
    assert got["change"]["distance_mm"]["change"] == pytest.approx(3.5)
    assert got["change"]["infection_grade"] == {"current": 1, "previous": 2}
    # the healing progress is the client's own computation on the same points
    want = area_history([
        {"visit": {"id": before}, "wound": [{"measured_at": (T0 - timedelta(days=14)).isoformat(),
                                             "area_mm2": 600.0}]},
        {"visit": {"id": v1}, "wound": [{"measured_at": (T0 + timedelta(seconds=6)).isoformat(),
                                         "area_mm2": 412.0}]},
    ])  # fmt: skip
    assert got["progress"]["fit"]["healing_day"] == pytest.approx(want["fit"]["healing_day"])
    assert got["healing"]["par_pct"] == pytest.approx(100 * (1 - 412 / 600))
    assert got["healing"]["healing_day"] == pytest.approx(want["fit"]["healing_day"])
    assert [p["visit"] for p in got["progress"]["points"]] == [before, v1]
    (cam,) = got["cameras"]
    assert cam["stream"] == STREAM and cam["previous"] is None  # the earlier visit: no camera
    assert cam["current"]["key_index"] == FIRST_INDEX
    frame = await s.http.get(cam["current"]["frame"], headers=s.h("doc1"))
    roi = await s.http.get(cam["current"]["roi"], headers=s.h("doc1"))
    assert frame.status_code == 200 and roi.status_code == 200
    async with s.ctx.sessions() as db:
        rows = (await db.scalars(select(AuditEvent).where(AuditEvent.entity_type == "Media"))).all()
    compared = {(e.entity_id, e.outcome) for e in rows if (e.detail or {}).get("view") == "compare"}
    assert compared == {(v1, "success"), (before, "success")}
    assert all(str(e.patient_id) == s.world["p1"] for e in rows)


async def test_no_previous_and_explicit_previous(server: Server) -> None:
    s, v1 = server, server.world["v1"]
    before = s.earlier["without_media"]  # named explicitly: any earlier visit of the patient
    r = await s.http.get(f"/visits/{v1}/compare", params={"previous": before},
                         headers=s.h("nurse1"))  # fmt: skip
    assert r.status_code == 200, r.text
    got = r.json()
    assert got["previous"]["visit"] == before and got["previous"]["wound_latest"] is None
    assert got["change"]["area_mm2"]["change"] is None
    assert got["healing"]["healing_day"] is None and got["progress"]["fit"] is None
    r = await s.http.get(f"/visits/{s.earlier['with_media']}/compare", headers=s.h("doc1"))
    assert r.status_code == 200 and r.json()["previous"] is None


async def test_compare_refusals(server: Server) -> None:
    s, v1 = server, server.world["v1"]
    url = f"/visits/{v1}/compare"
    assert (await s.http.get(url)).status_code == 401
    for who, status in (("doc2", 404), ("nurse2", 404), ("admin", 403), ("robot1", 403)):
        r = await s.http.get(url, headers=s.h(who))
        assert r.status_code == status, (who, r.text)
        assert r.headers["content-type"] == "application/problem+json"
    r = await s.http.get(url, params={"previous": v1}, headers=s.h("doc1"))
    assert r.status_code == 422
    async with s.ctx.sessions() as db:
        other = Encounter(
            id=uuid.uuid4(),
            robot_id=uuid.UUID(s.world["robot1"]),
            patient_id=uuid.UUID(s.world["p2"]),
            practitioner_id=uuid.UUID(s.world["doc1"]),
            nurse_id=uuid.UUID(s.world["nurse1"]),
            period_start=T0,
        )
        db.add(other)
        await db.commit()  # fmt: skip
    r = await s.http.get(url, params={"previous": str(other.id)}, headers=s.h("doc1"))
    assert r.status_code == 422 and "another patient" in r.json()["detail"]
    r = await s.http.get(url, params={"previous": str(uuid.uuid4())}, headers=s.h("doc1"))
    assert r.status_code == 404
