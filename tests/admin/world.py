"""A small hospital for the admin tests, created through the API itself."""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx
from sqlalchemy import select

from admin.config import AdminSettings
from shared.db import Role, User
from shared.db.engine import make_engine, make_sessionmaker
from shared.security.passwords import Passwords
from tests.conftest import TEST_PASSWORD, bearer, login

T0 = datetime(2027, 3, 1, 9, 0, tzinfo=UTC)


@dataclass
class World:
    ids: dict[str, str] = field(default_factory=dict)
    headers: dict[str, dict[str, str]] = field(default_factory=dict)
    robot_secrets: dict[str, str] = field(default_factory=dict)

    def __getitem__(self, key: str) -> str:
        return self.ids[key]


async def create_admin(settings: AdminSettings, username: str = "admin") -> uuid.UUID:
    engine = make_engine(settings.resolved_database_url)
    try:
        async with make_sessionmaker(engine)() as db:
            existing = await db.scalar(select(User).where(User.username == username))
            if existing:
                return existing.id
            user = User(
                id=uuid.uuid4(),
                username=username,
                display_name="Admin",
                role=Role.admin,
                password_hash=Passwords(settings.password_policy).hash(TEST_PASSWORD),
            )
            db.add(user)
            await db.commit()
            return user.id
    finally:
        await engine.dispose()


async def ok(resp: httpx.Response, status: int = 200) -> Any:
    assert resp.status_code == status, f"{resp.request.method} {resp.request.url}: {resp.text}"
    return resp.json() if resp.content else None


async def build_world(client: httpx.AsyncClient, settings: AdminSettings) -> World:
    """admin; physicians doc1, doc2, doc3; nurses nurse1, nurse2; robots robot1, robot2;
    patients p1 (doc1's), p2 (doc2's), p3 (nobody's); appointment a1 and visit v1
    (robot1, p1, doc1, nurse1)."""
    w = World()
    w.ids["admin"] = str(await create_admin(settings))
    w.headers["admin"] = bearer((await login(client, "admin"))["access_token"])
    h = w.headers["admin"]
    for name, role in (
        ("doc1", "physician"),
        ("doc2", "physician"),
        ("doc3", "physician"),
        ("nurse1", "nurse"),
        ("nurse2", "nurse"),
    ):
        user = await ok(
            await client.post(
                "/users",
                headers=h,
                json={
                    "username": name,
                    "display_name": name.title(),
                    "role": role,
                    "password": TEST_PASSWORD,
                },
            ),
            201,
        )
        w.ids[name] = user["id"]
        w.headers[name] = bearer((await login(client, name))["access_token"])
    for name in ("robot1", "robot2"):
        creds = await ok(
            await client.post(
                "/robots", headers=h, json={"serial_number": name.upper(), "display_name": name}
            ),
            201,
        )
        w.ids[name] = creds["robot"]["id"]
        w.robot_secrets[name] = creds["client_secret"]
        tok = await ok(
            await client.post(
                "/auth/token",
                data={
                    "grant_type": "client_credentials",
                    "client_id": creds["client_id"],
                    "client_secret": creds["client_secret"],
                },
            )
        )
        w.headers[name] = bearer(tok["access_token"])
    for name, doc in (("p1", "doc1"), ("p2", "doc2"), ("p3", None)):
        patient = await ok(
            await client.post(
                "/patients",
                headers=h,
                json={
                    "identifier": f"MRN-{name}",
                    "family_name": f"Family-{name}",
                    "given_name": f"Given-{name}",
                    "birth_date": "1950-05-17",
                },
            ),
            201,
        )
        w.ids[name] = patient["id"]
        if doc:
            await ok(
                await client.post(
                    f"/patients/{patient['id']}/care-team",
                    headers=h,
                    json={"practitioner_id": w.ids[doc]},
                ),
                201,
            )
    appt = await ok(await client.post("/appointments", headers=h, json=booking(w)), 201)
    w.ids["a1"] = appt["id"]
    visit = await ok(
        await client.post(
            "/visits",
            headers=h,
            json={
                "appointment_id": appt["id"],
                "robot_id": w["robot1"],
                "patient_id": w["p1"],
                "practitioner_id": w["doc1"],
                "nurse_id": w["nurse1"],
                "period_start": T0.isoformat(),
                "duration_s": 900,
                "status": "completed",
            },
        ),
        201,
    )
    w.ids["v1"] = visit["id"]
    return w


def booking(w: World, start: datetime = T0, minutes: int = 30, **over: str) -> dict[str, Any]:
    body: dict[str, Any] = {
        "robot_id": w["robot1"],
        "patient_id": w["p1"],
        "practitioner_id": w["doc1"],
        "nurse_id": w["nurse1"],
        "starts_at": start.isoformat(),
        "ends_at": (start + timedelta(minutes=minutes)).isoformat(),
    }
    body.update(over)
    return body
