"""Emergency access: needs a reason, expires, and is always flagged in the audit trail."""

from __future__ import annotations

import httpx

from tests.admin.world import World, ok


async def test_break_glass_grants_flagged_access(client: httpx.AsyncClient, world: World) -> None:
    doc2 = world.headers["doc2"]
    p1 = world["p1"]
    assert (await client.get(f"/patients/{p1}", headers=doc2)).status_code == 403
    r = await client.post(f"/patients/{p1}/break-glass", headers=doc2, json={"reason": "help"})
    assert r.status_code == 422  # reason too short
    reason = "patient collapsed, treating physician unreachable"
    grant = await ok(
        await client.post(f"/patients/{p1}/break-glass", headers=doc2, json={"reason": reason}), 201
    )
    assert grant["reason"] == reason
    await ok(await client.get(f"/patients/{p1}", headers=doc2))
    await ok(await client.get(f"/patients/{p1}/visits", headers=doc2))
    await ok(await client.get(f"/visits/{world['v1']}", headers=doc2))
    # Break-glass never widens listings.
    listing = await ok(await client.get("/patients", headers=doc2))
    assert p1 not in {p["id"] for p in listing["items"]}

    audit = await ok(
        await client.get(
            "/audit",
            headers=world.headers["admin"],
            params={"actor_id": world["doc2"], "limit": 200},
        )
    )
    flagged = [e for e in audit["items"] if e["break_glass"]]
    kinds = sorted(e["entity_type"] for e in flagged)
    assert kinds == ["BreakGlass", "Encounter", "Encounter", "Patient"]
    assert all(e["patient_id"] == p1 for e in flagged)
    denied = [e for e in audit["items"] if e["outcome"] == "denied"]
    assert len(denied) == 1 and denied[0]["patient_id"] == p1 and not denied[0]["break_glass"]


async def test_only_physicians_break_glass(client: httpx.AsyncClient, world: World) -> None:
    body = {"reason": "patient collapsed, treating physician unreachable"}
    for who in ("nurse1", "admin", "robot1"):
        r = await client.post(
            f"/patients/{world['p2']}/break-glass", headers=world.headers[who], json=body
        )
        assert r.status_code == 403, who
