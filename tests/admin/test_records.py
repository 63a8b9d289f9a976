"""Records through the API: create/read/update/deactivate, filters, pages, errors."""

from __future__ import annotations

from datetime import timedelta

import httpx
import pytest

from tests.admin.world import T0, World, booking, ok


async def test_patient_lifecycle_and_filters(client: httpx.AsyncClient, world: World) -> None:
    h = world.headers["admin"]
    listing = await ok(await client.get("/patients", headers=h, params={"q": "family-p"}))
    assert listing["total"] == 3
    one = await ok(await client.get("/patients", headers=h, params={"identifier": "MRN-p2"}))
    assert [p["id"] for p in one["items"]] == [world["p2"]]
    await ok(await client.patch(f"/patients/{world['p3']}", headers=h, json={"active": False}))
    active = await ok(await client.get("/patients", headers=h, params={"active": True}))
    assert world["p3"] not in {p["id"] for p in active["items"]}
    again = await ok(await client.get(f"/patients/{world['p3']}", headers=h))
    assert again["active"] is False  # deactivated, never deleted


async def test_physician_lists_only_own_patients(client: httpx.AsyncClient, world: World) -> None:
    mine = await ok(await client.get("/patients", headers=world.headers["doc1"]))
    assert [p["id"] for p in mine["items"]] == [world["p1"]]
    nurse = await ok(await client.get("/patients", headers=world.headers["nurse1"]))
    assert [p["id"] for p in nurse["items"]] == [world["p1"]]


async def test_pagination(client: httpx.AsyncClient, world: World) -> None:
    h = world.headers["admin"]
    for i in range(7):
        await ok(
            await client.post(
                "/appointments", headers=h, json=booking(world, T0 + timedelta(days=1, hours=i))
            ),
            201,
        )
    seen = []
    for offset in (0, 3, 6):
        page = await ok(
            await client.get(
                f"/robots/{world['robot1']}/agenda",
                headers=h,
                params={"limit": 3, "offset": offset},
            )
        )
        assert page["total"] == 8 and page["limit"] == 3 and page["offset"] == offset
        seen += [a["starts_at"] for a in page["items"]]
    assert len(seen) == 8 and seen == sorted(seen)
    r = await client.get("/appointments", headers=h, params={"limit": 0})
    assert r.status_code == 422


async def test_agenda_time_window(client: httpx.AsyncClient, world: World) -> None:
    h = world.headers["robot1"]
    inside = await ok(
        await client.get(
            f"/robots/{world['robot1']}/agenda",
            headers=h,
            params={
                "from": (T0 - timedelta(hours=1)).isoformat(),
                "to": (T0 + timedelta(hours=1)).isoformat(),
            },
        )
    )
    assert [a["id"] for a in inside["items"]] == [world["a1"]]
    outside = await ok(
        await client.get(
            f"/robots/{world['robot1']}/agenda",
            headers=h,
            params={"from": (T0 + timedelta(hours=1)).isoformat()},
        )
    )
    assert outside["total"] == 0
    naive = await client.get(
        f"/robots/{world['robot1']}/agenda", headers=h, params={"from": "2027-03-01T09:00:00"}
    )
    assert naive.status_code == 422


async def test_validation_errors_name_the_field(client: httpx.AsyncClient, world: World) -> None:
    h = world.headers["admin"]
    r = await client.post(
        "/appointments", headers=h, json={**booking(world), "ends_at": T0.isoformat()}
    )
    assert r.status_code == 422
    assert r.headers["content-type"] == "application/problem+json"
    problem = r.json()
    assert problem["status"] == 422 and problem["type"].endswith("validation")
    r = await client.post(
        "/users",
        headers=h,
        json={"username": "x!", "display_name": "", "role": "wizard", "password": "short"},
    )
    fields = {e["field"] for e in r.json()["errors"]}
    assert fields == {"body.username", "body.display_name", "body.role", "body.password"}
    r = await client.post(
        "/patients",
        headers=h,
        json={
            "identifier": "MRN-z",
            "family_name": "A",
            "given_name": "B",
            "birth_date": "2999-01-01",
        },
    )
    assert r.status_code == 422 and r.json()["errors"][0]["field"] == "body.birth_date"


async def test_rule_violations_name_the_field(client: httpx.AsyncClient, world: World) -> None:
    h = world.headers["admin"]
    r = await client.post(
        "/appointments",
        headers=h,
        json=booking(world, T0 + timedelta(days=2), nurse_id=world["doc2"]),
    )
    assert r.status_code == 422 and r.json()["field"] == "nurse_id"


async def test_unique_keys_conflict(client: httpx.AsyncClient, world: World) -> None:
    h = world.headers["admin"]
    r = await client.post(
        "/patients", headers=h, json={"identifier": "MRN-p1", "family_name": "A", "given_name": "B"}
    )
    assert r.status_code == 409 and r.json()["field"] == "identifier"
    r = await client.post(
        "/robots", headers=h, json={"serial_number": "ROBOT1", "display_name": "dup"}
    )
    assert r.status_code == 409


async def test_failed_request_leaves_nothing_half_written(
    client: httpx.AsyncClient, world: World
) -> None:
    h = world.headers["admin"]
    before = (await ok(await client.get("/audit", headers=h)))["total"]
    r = await client.post(
        "/patients", headers=h, json={"identifier": "MRN-p1", "family_name": "A", "given_name": "B"}
    )
    assert r.status_code == 409
    after = (await ok(await client.get("/audit", headers=h)))["total"]
    # One entry: the first listing of the trail itself. Nothing for the failed create.
    assert after == before + 1
    newest = (await ok(await client.get("/audit", headers=h, params={"limit": 1})))["items"][0]
    assert newest["entity_type"] == "AuditEvent"
    patients = await ok(await client.get("/patients", headers=h, params={"identifier": "MRN-p1"}))
    assert patients["total"] == 1


async def test_visit_comments_are_for_physicians(client: httpx.AsyncClient, world: World) -> None:
    v = f"/visits/{world['v1']}"
    written = await ok(
        await client.patch(
            v, headers=world.headers["doc1"], json={"comments": "wound edges closing"}
        )
    )
    assert written["comments"] == "wound edges closing"
    assert (await ok(await client.get(v, headers=world.headers["admin"])))["comments"] is None
    assert (await ok(await client.get(v, headers=world.headers["nurse1"])))["comments"] is None
    r = await client.patch(v, headers=world.headers["admin"], json={"comments": "x"})
    assert r.status_code == 403
    r = await client.patch(v, headers=world.headers["doc1"], json={"duration_s": 1})
    assert r.status_code == 403
    r = await client.patch(v, headers=world.headers["doc2"], json={"comments": "x"})
    assert r.status_code == 403


async def test_nurse_sees_only_escorted_visits(client: httpx.AsyncClient, world: World) -> None:
    mine = await ok(await client.get("/visits", headers=world.headers["nurse1"]))
    assert [v["id"] for v in mine["items"]] == [world["v1"]]
    other = await client.get("/visits", headers=world.headers["nurse2"])
    assert other.json()["total"] == 0


async def test_robot_credentials_rotate(client: httpx.AsyncClient, world: World) -> None:
    h = world.headers["admin"]
    creds = await ok(await client.post(f"/robots/{world['robot1']}/credentials", headers=h))
    assert len(bytes.fromhex(creds["device_key_hex"])) == 32
    old = await client.post(
        "/auth/token",
        data={
            "grant_type": "client_credentials",
            "client_id": "ROBOT1",
            "client_secret": world.robot_secrets["robot1"],
        },
    )
    assert old.status_code == 401
    new = await client.post(
        "/auth/token",
        data={
            "grant_type": "client_credentials",
            "client_id": "ROBOT1",
            "client_secret": creds["client_secret"],
        },
    )
    assert new.status_code == 200


@pytest.mark.parametrize("method", ["PUT", "DELETE"])
async def test_wrong_method_is_problem_json(
    client: httpx.AsyncClient, world: World, method: str
) -> None:
    r = await client.request(method, "/patients", headers=world.headers["admin"])
    assert r.status_code == 405
    assert r.headers["content-type"] == "application/problem+json"


async def test_405_names_the_allowed_methods(client: httpx.AsyncClient, world: World) -> None:
    r = await client.put(f"/patients/{world['p1']}", headers=world.headers["admin"])
    assert r.status_code == 405 and r.headers["allow"] == "GET, PATCH"


def test_schema_limits_fit_the_columns() -> None:
    """Every length the API accepts fits the column it is stored in (on PostgreSQL too)."""
    from sqlalchemy import Enum, String

    from admin import schemas
    from shared.db import Patient, Robot, User

    checked = 0
    for model, table in (
        (schemas.PatientCreate, Patient),
        (schemas.PatientUpdate, Patient),
        (schemas.RobotCreate, Robot),
        (schemas.RobotUpdate, Robot),
        (schemas.UserCreate, User),
        (schemas.UserUpdate, User),
    ):
        props = model.model_json_schema()["properties"]
        for name, prop in props.items():
            column = table.__table__.columns.get(name)
            if (
                column is None
                or not isinstance(column.type, String)
                or isinstance(column.type, Enum)
            ):
                continue
            variants = prop.get("anyOf", [prop])
            limits = [v["maxLength"] for v in variants if "maxLength" in v]
            patterns = [v["pattern"] for v in variants if "pattern" in v]
            assert limits or patterns, f"{model.__name__}.{name} has no length limit"
            for limit in limits:
                assert limit <= column.type.length, f"{model.__name__}.{name}: {limit}"
            checked += 1
    assert checked >= 15
