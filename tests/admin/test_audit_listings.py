"""Listings are traceable to each patient they returned ("who saw Jane's visits").

Issue 13: ``GET /visits``, ``GET /appointments`` and robot agendas recorded one entry with a
count and ``patient_id`` null, so a query on a patient missed them.
"""

from __future__ import annotations

from datetime import timedelta

import httpx
import pytest

from admin.config import AdminSettings
from tests.admin.audit_helpers import entries_since, head_seq
from tests.admin.world import T0, World, booking, ok


async def _second_patient_records(client: httpx.AsyncClient, world: World) -> None:
    """A visit of p3 by doc1 and a booking of p2 escorted by nurse1, robot1 (next day)."""
    h = world.headers["admin"]
    await ok(
        await client.post(
            "/visits",
            headers=h,
            json={
                "robot_id": world["robot1"],
                "patient_id": world["p3"],
                "practitioner_id": world["doc1"],
                "nurse_id": world["nurse1"],
                "period_start": (T0 + timedelta(days=1)).isoformat(),
            },
        ),
        201,
    )
    await ok(
        await client.post(
            "/appointments",
            headers=h,
            json=booking(world, T0 + timedelta(days=2), patient_id=world["p2"]),
        ),
        201,
    )


CASES = {
    # listing, who, expected patients, entity type
    "visits": ("/visits", "doc1", ("p1", "p3"), "Encounter"),
    "appointments": ("/appointments", "nurse1", ("p1", "p2"), "Appointment"),
    "agenda-admin": ("/robots/{robot1}/agenda", "admin", ("p1", "p2"), "Appointment"),
    "agenda-robot": ("/robots/{robot1}/agenda", "robot1", ("p1", "p2"), "Appointment"),
}


@pytest.mark.parametrize("case", sorted(CASES))
async def test_listing_records_each_patient_returned(
    client: httpx.AsyncClient, world: World, settings: AdminSettings, case: str
) -> None:
    path, who, patients, entity = CASES[case]
    await _second_patient_records(client, world)
    mark = await head_seq(settings)
    listing = await ok(
        await client.get(path.format(robot1=world["robot1"]), headers=world.headers[who])
    )
    returned = {item["patient_id"] for item in listing["items"]}
    assert returned == {world[p] for p in patients}
    reads = [
        e
        for e in await entries_since(settings, mark)
        if e["action"] == "R" and e["entity_type"] == entity
    ]
    assert {e["patient_id"] for e in reads} == returned  # one entry per patient, none null
    assert len(reads) == len(returned)
    assert all(e["actor_id"] == world[who] and e["outcome"] == "success" for e in reads)
    for e in reads:  # which of the patient's records were shown
        shown = {i["id"] for i in listing["items"] if i["patient_id"] == e["patient_id"]}
        assert set(e["detail"]["ids"]) == shown
    # "Who saw p2's (or p3's) records" is a query on patient_id.
    other = world[patients[1]]
    trail = await ok(
        await client.get(
            "/audit",
            headers=world.headers["admin"],
            params={"patient_id": other, "actor_id": world[who]},
        )
    )
    assert any(e["action"] == "R" and e["entity_type"] == entity for e in trail["items"])


async def test_an_empty_listing_still_records_the_read(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    mark = await head_seq(settings)
    listing = await ok(
        await client.get(
            "/visits", headers=world.headers["doc2"], params={"patient_id": world["p2"]}
        )
    )
    assert listing["total"] == 0
    reads = [e for e in await entries_since(settings, mark) if e["action"] == "R"]
    assert len(reads) == 1 and reads[0]["patient_id"] == world["p2"]
    assert reads[0]["detail"]["count"] == 0
