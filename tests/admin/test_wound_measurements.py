"""Wound measurements as records: who may write and read them, validation, audit."""

from __future__ import annotations

from datetime import UTC, datetime

import httpx

from shared.wound.records import measurement
from tests.admin.world import World, ok

REPORT = {
    "area_mm2": 412.5,
    "projected_area_mm2": 380.1,
    "length_mm": 31.0,
    "width_mm": 17.2,
    "perimeter_mm": 88.0,
    "tissue_fractions": {"granulation": 0.7, "slough": 0.2, "necrosis": 0.05, "other": 0.05},
    "redness": {"delta_a": 9.1, "grade": 2, "erythema_index": 30.0, "wound_bed_a": 24.0},
    "infected_regions": [
        {
            "grade": 2,
            "area_mm2": 55.0,
            "mean_delta_a": 9.5,
            "peak_delta_a": 14.0,
            "reach_mm": 9.0,
            "bbox": [10, 20, 30, 40],
        },
    ],  # fmt: skip
}


def _body(day: int = 1) -> dict:
    return measurement(REPORT, datetime(2027, 3, day, 9, 0, tzinfo=UTC))


async def test_robot_physician_and_nurse_record_admin_does_not(
    client: httpx.AsyncClient, world: World
) -> None:
    url = f"/visits/{world['v1']}/wound-measurements"
    made = await ok(await client.post(url, headers=world.headers["robot1"], json=_body(2)), 201)
    assert made["area_mm2"] == 412.5 and made["infected_regions"][0]["grade"] == 2
    await ok(await client.post(url, headers=world.headers["doc1"], json=_body(1)), 201)
    await ok(await client.post(url, headers=world.headers["nurse1"], json=_body(3)), 201)
    for who, status in (("robot2", 404), ("doc2", 403), ("nurse2", 404), ("admin", 403)):
        r = await client.post(url, headers=world.headers[who], json=_body())
        assert r.status_code == status, who
        assert r.headers["content-type"].startswith("application/problem+json")
    listed = await ok(await client.get(url, headers=world.headers["doc1"]))
    assert [m["measured_at"][:10] for m in listed] == ["2027-03-01", "2027-03-02", "2027-03-03"]
    assert (await client.get(url, headers=world.headers["doc2"])).status_code == 403
    assert (await client.get(url, headers=world.headers["robot1"])).status_code == 403
    assert (await client.get(url, headers=world.headers["admin"])).status_code == 403
    assert (await client.get(url)).status_code == 401


async def test_bad_measurements_are_refused(client: httpx.AsyncClient, world: World) -> None:
    url = f"/visits/{world['v1']}/wound-measurements"
    h = world.headers["doc1"]
    for change in (
        {"area_mm2": -1.0},
        {"infection_grade": 7},
        {"tissue_fractions": {"granulation": 1.5}},
        {"tissue_fractions": {"glitter": 0.1}},
        {"measured_at": "2027-03-01 09:00"},
        {"infected_regions": [{"grade": 1}]},
        {"unknown_field": 1},
    ):
        r = await client.post(url, headers=h, json={**_body(), **change})
        assert r.status_code == 422, change
        assert r.json()["status"] == 422
    r = await client.post(
        "/visits/00000000-0000-0000-0000-000000000000/wound-measurements", headers=h, json=_body()
    )
    assert r.status_code in (403, 404)
    listed = await ok(await client.get(url, headers=h))
    assert listed == []  # nothing half-stored


async def test_writes_and_reads_are_audited(client: httpx.AsyncClient, world: World) -> None:
    url = f"/visits/{world['v1']}/wound-measurements"
    made = await ok(await client.post(url, headers=world.headers["doc1"], json=_body()), 201)
    await ok(await client.get(url, headers=world.headers["doc1"]))
    events = await ok(
        await client.get(
            "/audit", headers=world.headers["admin"], params={"actor_id": world["doc1"]}
        )
    )
    mine = {
        (e["action"], e["entity_id"])
        for e in events["items"]
        if e["entity_type"] == "WoundMeasurement"
    }
    assert ("C", made["id"]) in mine and ("R", None) in mine
    assert all(
        e["patient_id"] == world["p1"]
        for e in events["items"]
        if e["entity_type"] == "WoundMeasurement"
    )
