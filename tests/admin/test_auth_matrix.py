"""Every endpoint x every caller gives the expected status; nothing answers anonymously.

Callers: anonymous, an expired token, a token signed by another key, admin, doc1 (treats
p1), doc2 (treats p2, not p1: "another physician's patient"), nurse1 (escorts p1's visit),
robot1 (owns the agenda under test).
"""

from __future__ import annotations

import re
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta
from typing import Any

import httpx
import pytest
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
from fastapi import FastAPI

from shared.security.keys import Keyring
from shared.security.tokens import issue_access_token
from tests.admin.world import T0, World, booking
from tests.conftest import bearer

STAFF = ("admin", "doc1", "doc2", "nurse1", "robot1")
PUBLIC = {("GET", "/health"), ("POST", "/auth/token"), ("POST", "/auth/refresh")}


@dataclass
class Case:
    method: str
    route: str
    expected: dict[str, int]  # caller -> status; callers not named get `default`
    default: int = 403
    body: Any = None

    def path(self, w: World) -> str:
        return self.route.format(**w.ids)


def only_admin(ok: int = 200) -> dict[str, int]:
    return {"admin": ok}


def cases(w: World) -> list[Case]:
    slot = iter(range(1, 100))

    def new_booking() -> dict[str, Any]:
        return booking(w, T0 + timedelta(days=10, hours=next(slot)))

    return [
        Case("GET", "/auth/me", dict.fromkeys(STAFF, 200)),
        Case(
            "POST", "/auth/logout", dict.fromkeys(STAFF, 400), body={"refresh_token": "not-a-token"}
        ),
        Case(
            "POST",
            "/users",
            only_admin(201),
            body={
                "username": f"u{uuid.uuid4().hex[:8]}",
                "display_name": "X",
                "role": "nurse",
                "password": "long-enough-password",
            },
        ),
        Case("GET", "/users", only_admin()),
        Case("GET", "/users/{doc3}", only_admin()),
        Case("PATCH", "/users/{doc3}", only_admin(), body={"display_name": "Doc Three"}),
        Case(
            "POST",
            "/robots",
            only_admin(201),
            body={"serial_number": f"R{uuid.uuid4().hex[:8]}", "display_name": "r"},
        ),
        Case("GET", "/robots", only_admin()),
        Case("GET", "/robots/{robot1}", {"admin": 200, "robot1": 200}),
        Case("PATCH", "/robots/{robot2}", only_admin(), body={"location": "ward 9"}),
        Case("POST", "/robots/{robot2}/credentials", only_admin()),
        Case("GET", "/robots/{robot1}/agenda", {"admin": 200, "robot1": 200}),
        Case("GET", "/robots/{robot2}/agenda", {"admin": 200}),
        Case(
            "POST",
            "/patients",
            only_admin(201),
            body={"identifier": f"M{uuid.uuid4().hex[:8]}", "family_name": "F", "given_name": "G"},
        ),
        Case("GET", "/patients", {"admin": 200, "doc1": 200, "doc2": 200, "nurse1": 200}),
        Case("GET", "/patients/{p1}", {"admin": 200, "doc1": 200, "nurse1": 200}),
        Case("PATCH", "/patients/{p1}", only_admin(), body={"ward": "W3"}),
        Case("GET", "/patients/{p1}/visits", {"admin": 200, "doc1": 200, "nurse1": 200}),
        Case("GET", "/patients/{p1}/care-team", only_admin()),
        Case(
            "POST", "/patients/{p1}/care-team", only_admin(201), body={"practitioner_id": w["doc3"]}
        ),
        Case("DELETE", "/patients/{p1}/care-team/{doc3}", only_admin(204)),
        Case(
            "POST",
            "/patients/{p3}/break-glass",
            {"doc1": 201, "doc2": 201},
            body={"reason": "cardiac arrest on ward, attending unavailable"},
        ),
        Case("POST", "/appointments", only_admin(201), body=new_booking),
        Case("GET", "/appointments", dict.fromkeys(STAFF, 200)),
        Case(
            "GET",
            "/appointments/{a1}",
            {"admin": 200, "doc1": 200, "nurse1": 200, "robot1": 200},
            default=404,
        ),
        Case("PATCH", "/appointments/{a1}", only_admin(), body={"description": "wound check"}),
        Case(
            "POST",
            "/visits",
            only_admin(201),
            body={
                "robot_id": w["robot1"],
                "patient_id": w["p1"],
                "practitioner_id": w["doc1"],
                "nurse_id": w["nurse1"],
                "period_start": T0.isoformat(),
            },
        ),
        Case("GET", "/visits", {"admin": 200, "doc1": 200, "doc2": 200, "nurse1": 200}),
        Case("GET", "/visits/{v1}", {"admin": 200, "doc1": 200, "nurse1": 200}),
        Case("PATCH", "/visits/{v1}", only_admin(), body={"duration_s": 1200}),
        Case(
            "POST",
            "/visits/{v1}/wound-measurements",
            {"doc1": 201, "nurse1": 201, "robot1": 201},
            body={"measured_at": T0.isoformat(), "area_mm2": 100.0, "method": "matrix"},
        ),
        Case("GET", "/visits/{v1}/wound-measurements", {"doc1": 200, "nurse1": 200}),
        Case(
            "POST",
            "/visits/{v1}/distance-measurements",
            {"doc1": 201, "nurse1": 201, "robot1": 201},
            body={"measured_at": T0.isoformat(), "distance_mm": 600.0, "method": "matrix"},
        ),
        Case("GET", "/visits/{v1}/distance-measurements", {"doc1": 200, "nurse1": 200}),
        Case("GET", "/visits/{v1}/comments", {"doc1": 200}),
        Case("POST", "/visits/{v1}/comments", {"doc1": 201}, body={"body": "noted"}),
        Case("GET", "/audit", only_admin()),
        Case(
            "POST",
            "/on-call",
            only_admin(201),
            body={
                "user_id": w.ids["doc3"],
                "starts_at": T0.isoformat(),
                "ends_at": (T0 + timedelta(hours=8)).isoformat(),
            },
        ),
        Case("GET", "/on-call", {"admin": 200, "doc1": 200, "doc2": 200, "nurse1": 200}),
        Case("DELETE", "/on-call/{a1}", {"admin": 404}),  # not a shift's id
        # nobody is on call now: the robot may ask, and is told so
        Case("POST", "/unscheduled-encounters", {"robot1": 409}, body={}),
        # p3 is no unknown patient: the admin may merge, and is refused
        Case("POST", "/patients/{p3}/merge", {"admin": 422}, body={"target_id": w.ids["p1"]}),
    ]


def bad_tokens(keys: Keyring) -> dict[str, dict[str, str]]:
    past = datetime.now(UTC) - timedelta(hours=1)
    expired = issue_access_token(
        keys.signing_key,
        subject_kind="user",
        subject_id=uuid.uuid4(),
        role="admin",
        ttl=timedelta(minutes=5),
        now=past,
    )
    forged = issue_access_token(
        Ed25519PrivateKey.generate(),
        subject_kind="user",
        subject_id=uuid.uuid4(),
        role="admin",
        ttl=timedelta(minutes=5),
    )
    return {
        "anonymous": {},
        "expired": bearer(expired),
        "forged": bearer(forged),
        "garbage": {"Authorization": "Bearer not.a.jwt"},
        "basic": {"Authorization": "Basic YWRtaW46YWRtaW4="},
    }


async def _send(
    client: httpx.AsyncClient, case: Case, w: World, headers: dict[str, str]
) -> httpx.Response:
    body = case.body() if callable(case.body) else case.body
    return await client.request(
        case.method, case.path(w), headers=headers, json=body if body is not None else None
    )


def test_every_route_is_in_the_matrix(app: FastAPI) -> None:
    """A new endpoint must be added to the matrix (and so to the rules) to pass."""
    schema_ops = {
        (method.upper(), _generic(path))
        for path, ops in app.openapi()["paths"].items()
        for method in ops
    }
    fake = World(
        ids={
            k: str(uuid.uuid4())
            for k in (
                "doc1",
                "doc2",
                "doc3",
                "nurse1",
                "robot1",
                "robot2",
                "p1",
                "p2",
                "p3",
                "a1",
                "v1",
            )
        }
    )
    covered = {(c.method, _generic(c.route)) for c in cases(fake)}
    assert schema_ops - PUBLIC == covered


def _generic(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "{}", path)


async def test_matrix(client: httpx.AsyncClient, world: World, keys: Keyring) -> None:
    failures = []
    for case in cases(world):
        for caller, headers in bad_tokens(keys).items():
            resp = await _send(client, case, world, headers)
            if resp.status_code != 401:
                failures.append(f"{caller} {case.method} {case.route}: {resp.status_code}")
            elif resp.headers["content-type"] != "application/problem+json":
                failures.append(f"{caller} {case.method} {case.route}: not problem json")
        for caller in ("doc1", "doc2", "nurse1", "robot1", "admin"):  # admin last: it mutates
            resp = await _send(client, case, world, world.headers[caller])
            want = case.expected.get(caller, case.default)
            if resp.status_code != want:
                failures.append(
                    f"{caller} {case.method} {case.route}: {resp.status_code} "
                    f"(want {want}) {resp.text[:120]}"
                )
    assert not failures, "\n".join(failures)


@pytest.mark.parametrize("path", ["/no/such/route", "/users/not-a-uuid", "/patients"])
async def test_anonymous_gets_401_before_routing_or_validation(
    client: httpx.AsyncClient, path: str
) -> None:
    resp = await client.post(
        path, content=b"{not json", headers={"content-type": "application/json"}
    )
    assert resp.status_code == 401
    assert resp.headers["www-authenticate"].startswith("Bearer")
    assert resp.json()["type"].endswith("unauthorized")


async def test_public_routes_answer_anonymously(client: httpx.AsyncClient) -> None:
    assert (await client.get("/health")).status_code == 200
    assert (await client.get("/openapi.json")).status_code == 200
    assert (await client.get("/docs")).status_code == 200
