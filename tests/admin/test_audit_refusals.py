"""Refused accesses to patient data are audited (outcome ``denied``), 404s included.

Issue 13: a 404 of a visit or booking the caller may not see, and the 403s of the role
checks, left no entry, though the README says refused accesses are audited.
"""

from __future__ import annotations

import uuid
from typing import Any

import httpx
import pytest

from admin.config import AdminSettings
from tests.admin.audit_helpers import entries_since, head_seq
from tests.admin.world import World

MISSING = str(uuid.UUID(int=7))

# name: (method, path, who, JSON body, status, the patient recorded (world key), action)
CASES: dict[str, tuple[str, str, str, dict[str, Any] | None, int, str | None, str]] = {
    "visit-hidden-from-nurse": ("GET", "/visits/{v1}", "nurse2", None, 404, "p1", "R"),
    "visit-missing": ("GET", "/visits/" + MISSING, "doc1", None, 404, None, "R"),
    "visit-outside-care-team": ("GET", "/visits/{v1}", "doc2", None, 403, "p1", "R"),
    "visit-read-by-robot": ("GET", "/visits/{v1}", "robot1", None, 403, "p1", "R"),
    "visits-listed-by-robot": ("GET", "/visits", "robot1", None, 403, None, "R"),
    "visits-of-patient-by-robot": (
        "GET",
        "/visits?patient_id={p2}",
        "robot1",
        None,
        403,
        "p2",
        "R",
    ),
    "visit-status-by-nurse": (
        "PATCH",
        "/visits/{v1}",
        "nurse1",
        {"status": "cancelled"},
        403,
        "p1",
        "U",
    ),
    "visit-comments-by-admin": (
        "PATCH",
        "/visits/{v1}",
        "admin",
        {"comments": "x"},
        403,
        "p1",
        "U",
    ),
    "visit-hidden-patch": ("PATCH", "/visits/{v1}", "doc3", {"comments": "x"}, 403, "p1", "U"),
    "wounds-read-by-admin": (
        "GET",
        "/visits/{v1}/wound-measurements",
        "admin",
        None,
        403,
        "p1",
        "R",
    ),
    "wounds-hidden-from-nurse": (
        "GET",
        "/visits/{v1}/wound-measurements",
        "nurse2",
        None,
        404,
        "p1",
        "R",
    ),
    "booking-hidden-from-nurse": ("GET", "/appointments/{a1}", "nurse2", None, 404, "p1", "R"),
    "booking-missing": ("GET", "/appointments/" + MISSING, "doc1", None, 404, None, "R"),
    "booking-change-by-physician": (
        "PATCH",
        "/appointments/{a1}",
        "doc1",
        {"status": "cancelled"},
        403,
        "p1",
        "U",
    ),
    "agenda-of-another-robot": ("GET", "/robots/{robot1}/agenda", "robot2", None, 403, None, "R"),
    "agenda-by-physician": ("GET", "/robots/{robot1}/agenda", "doc1", None, 403, None, "R"),
}


@pytest.mark.parametrize("case", sorted(CASES))
async def test_refusal_is_audited_once_as_denied(
    client: httpx.AsyncClient, world: World, settings: AdminSettings, case: str
) -> None:
    method, path, who, body, status, patient, action = CASES[case]
    mark = await head_seq(settings)
    resp = await client.request(
        method, path.format(**world.ids), headers=world.headers[who], json=body
    )
    assert resp.status_code == status, resp.text
    new = await entries_since(settings, mark)
    assert len(new) == 1, new  # exactly one entry: the refusal (staged work rolled back)
    entry = new[0]
    assert entry["outcome"] == "denied"
    assert entry["action"] == action
    assert entry["actor_id"] == world[who]
    assert entry["patient_id"] == (world[patient] if patient else None)
    assert not entry["break_glass"]


async def test_a_refused_change_changes_nothing(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    v1 = f"/visits/{world['v1']}"
    before = (await client.get(v1, headers=world.headers["admin"])).json()
    r = await client.patch(v1, headers=world.headers["nurse1"], json={"status": "cancelled"})
    assert r.status_code == 403
    after = (await client.get(v1, headers=world.headers["admin"])).json()
    assert after == before
