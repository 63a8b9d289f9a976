"""No double booking: concurrent overlapping bookings of one robot, on both databases."""

from __future__ import annotations

import asyncio
from datetime import timedelta

import httpx

from tests.admin.world import T0, World, booking, ok

RACERS = 8


async def test_eight_concurrent_overlapping_bookings_give_one(
    client: httpx.AsyncClient, world: World
) -> None:
    h = world.headers["admin"]
    start = T0 + timedelta(days=3)
    # Eight different but overlapping slots (each shifted 5 minutes), all for robot1.
    bodies = [booking(world, start + timedelta(minutes=5 * i), 45) for i in range(RACERS)]
    responses = await asyncio.gather(
        *(client.post("/appointments", headers=h, json=b) for b in bodies)
    )
    codes = sorted(r.status_code for r in responses)
    assert codes == [201] + [409] * (RACERS - 1), [r.text for r in responses]
    winner = next(r.json() for r in responses if r.status_code == 201)
    for r in responses:
        if r.status_code == 409:
            problem = r.json()
            assert r.headers["content-type"] == "application/problem+json"
            assert problem["conflicting_appointment_id"] == winner["id"]
            assert winner["id"] in problem["detail"]
    listing = await ok(
        await client.get(
            "/appointments",
            headers=h,
            params={
                "robot_id": world["robot1"],
                "from": start.isoformat(),
                "to": (start + timedelta(hours=2)).isoformat(),
            },
        )
    )
    assert listing["total"] == 1


async def test_adjacent_bookings_do_not_collide(client: httpx.AsyncClient, world: World) -> None:
    h = world.headers["admin"]
    start = T0 + timedelta(days=4)
    await ok(await client.post("/appointments", headers=h, json=booking(world, start, 30)), 201)
    nxt = booking(world, start + timedelta(minutes=30), 30)
    await ok(await client.post("/appointments", headers=h, json=nxt), 201)


async def test_other_robot_same_time_is_fine_but_people_are_warned(
    client: httpx.AsyncClient, world: World
) -> None:
    h = world.headers["admin"]
    body = booking(world, T0, 30, robot_id=world["robot2"])  # a1 holds robot1, doc1, nurse1
    booked = await ok(await client.post("/appointments", headers=h, json=body), 201)
    codes = {w["code"] for w in booked["warnings"]}
    assert codes == {"physician_double_booked", "nurse_double_booked"}
    assert all(w["conflicting_appointment_id"] == world["a1"] for w in booked["warnings"])


async def test_cancelled_booking_frees_the_robot(client: httpx.AsyncClient, world: World) -> None:
    h = world.headers["admin"]
    r = await client.post("/appointments", headers=h, json=booking(world, T0, 30))
    assert r.status_code == 409 and r.json()["conflicting_appointment_id"] == world["a1"]
    await ok(
        await client.patch(
            f"/appointments/{world['a1']}",
            headers=h,
            json={"status": "cancelled", "cancellation_reason": "ill"},
        )
    )
    await ok(await client.post("/appointments", headers=h, json=booking(world, T0, 30)), 201)
    # Re-activating the cancelled one now collides with the new booking.
    r = await client.patch(f"/appointments/{world['a1']}", headers=h, json={"status": "booked"})
    assert r.status_code == 409


async def test_reschedule_into_a_taken_slot_is_refused(
    client: httpx.AsyncClient, world: World
) -> None:
    h = world.headers["admin"]
    later = await ok(
        await client.post(
            "/appointments", headers=h, json=booking(world, T0 + timedelta(hours=2), 30)
        ),
        201,
    )
    r = await client.patch(
        f"/appointments/{later['id']}",
        headers=h,
        json={
            "starts_at": (T0 + timedelta(minutes=10)).isoformat(),
            "ends_at": (T0 + timedelta(minutes=40)).isoformat(),
        },
    )
    assert r.status_code == 409
    assert r.json()["conflicting_appointment_id"] == world["a1"]
    unchanged = await ok(await client.get(f"/appointments/{later['id']}", headers=h))
    assert unchanged["starts_at"].startswith("2027-03-01T11:00:00")
