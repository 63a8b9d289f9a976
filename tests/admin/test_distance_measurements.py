"""Distance measurements as records (``POST/GET /visits/{id}/distance-measurements``): the
wound measurements' rules (the visit's robot, physician or nurse write; the care team
reads), validation, and audit."""

from __future__ import annotations

import uuid

import httpx
from sqlalchemy import select

from shared.db import AuditEvent
from shared.db.audit import AuditAction, AuditOutcome
from shared.db.engine import make_engine, make_sessionmaker
from tests.admin.world import World, ok

BODY = {
    "measured_at": "2027-03-01T09:00:05Z",
    "distance_mm": 1000.4,
    "per_camera_mm": [999.8, 1000.6, 1000.9, 1000.2],
    "interval_mm": [998.9, 1001.9],
    "confidence": 0.99,
    "method": "calibrated",
    "estimator": "closest-approach",
    "spread_mm": 0.4,
}


async def test_robot_physician_and_nurse_record_outsiders_do_not(
    client: httpx.AsyncClient, world: World, db_url: str
) -> None:
    url = f"/visits/{world['v1']}/distance-measurements"
    made = await ok(await client.post(url, headers=world.headers["robot1"], json=BODY), 201)
    assert made["estimator"] == "closest-approach" and made["spread_mm"] == 0.4
    assert made["interval_low_mm"] == 998.9 and made["per_camera_mm"][2] == 1000.9
    later = {**BODY, "measured_at": "2027-03-01T09:00:06Z", "estimator": "law-of-sines"}
    await ok(await client.post(url, headers=world.headers["doc1"], json=later), 201)
    plain = {k: v for k, v in BODY.items() if k not in ("estimator", "spread_mm", "interval_mm")}
    plain["measured_at"] = "2027-03-01T09:00:07Z"
    await ok(await client.post(url, headers=world.headers["nurse1"], json=plain), 201)
    for who, status in (("robot2", 404), ("doc2", 403), ("nurse2", 404), ("admin", 403)):
        r = await client.post(url, headers=world.headers[who], json=BODY)
        assert r.status_code == status, who
        assert r.headers["content-type"].startswith("application/problem+json")
    listed = await ok(await client.get(url, headers=world.headers["nurse1"]))
    assert [m["estimator"] for m in listed] == ["closest-approach", "law-of-sines", None]
    for who, status in (("doc2", 403), ("robot1", 403), ("admin", 403)):
        assert (await client.get(url, headers=world.headers[who])).status_code == status
    assert (await client.get(url)).status_code == 401
    r = await client.get(f"/visits/{uuid.uuid4()}/distance-measurements",
                         headers=world.headers["doc1"])  # fmt: skip
    assert r.status_code == 404
    engine = make_engine(db_url)
    try:
        async with make_sessionmaker(engine)() as db:
            rows = (await db.scalars(select(AuditEvent))).all()
    finally:
        await engine.dispose()
    mine = [e for e in rows if e.entity_type == "DistanceMeasurement"]
    assert (
        sum(e.action == AuditAction.create and e.outcome == AuditOutcome.success for e in mine) == 3
    )
    assert any(e.action == AuditAction.read and (e.detail or {}).get("count") == 3 for e in mine)
    assert all(str(e.patient_id) == world["p1"] for e in mine)
    denied = [
        e for e in rows if e.outcome == AuditOutcome.denied and str(e.actor_id) == world["doc2"]
    ]
    assert denied and all(str(e.patient_id) == world["p1"] for e in denied)


async def test_bad_distances_are_refused(client: httpx.AsyncClient, world: World) -> None:
    url = f"/visits/{world['v1']}/distance-measurements"
    h = world.headers["robot1"]
    for change in (
        {"distance_mm": 0},
        {"distance_mm": -5.0},
        {"distance_mm": 20_000.0},
        {"interval_mm": [1002.0, 998.0]},
        {"interval_mm": [998.0]},
        {"confidence": 1.5},
        {"estimator": "guess"},
        {"spread_mm": -1.0},
        {"per_camera_mm": [1000.0, -3.0]},
        {"measured_at": "2027-03-01T09:00:05"},
        {"method": ""},
        {"colour": "red"},
    ):
        r = await client.post(url, headers=h, json={**BODY, **change})
        assert r.status_code == 422, change
        assert r.headers["content-type"].startswith("application/problem+json")
    assert await ok(await client.get(url, headers=world.headers["doc1"])) == []
