"""``GET /patients/{id}/wound-progress``: three visits' wound measurements recorded through
the records API give the series, changes and prediction the offline computation gives from
the same reports; the prediction stored with each measurement is the one of its visit; only
the care team reads it, refusals audited."""

from __future__ import annotations

import math
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass
from datetime import timedelta
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi import FastAPI
from sqlalchemy import select

from admin.config import AdminSettings
from file_server.app import create_app
from file_server.config import FileServerSettings
from shared.db import AuditEvent
from shared.security.keys import Keyring
from shared.wound.history import from_record, series
from shared.wound.progress import progress
from shared.wound.records import measurement
from tests.admin.world import T0, World, build_world, ok


def _report(area: float, regions: list[tuple[float, float]]) -> dict[str, Any]:
    return {
        "area_mm2": area,
        "projected_area_mm2": area * 0.95,
        "tissue_fractions": {"granulation": 0.8, "slough": 0.2, "necrosis": 0.0, "other": 0.0},
        "redness": {"delta_a": 6.0, "grade": 1, "erythema_index": 20.0, "wound_bed_a": 25.0},
        "infected_regions": [
            {"grade": 1, "area_mm2": a * 0.9, "area_3d_mm2": a, "volume_mm3": v,
             "height_mm": 1.0, "colour_grade": 1, "mean_delta_a": 5.0, "peak_delta_a": 8.0,
             "reach_mm": 6.0, "bbox": [1, 2, 30, 40]}
            for a, v in regions
        ],
    }  # fmt: skip


#: Three visits a week apart: (day, report); the wound heals, the swelling goes down.
VISITS = [
    (0, _report(620.0, [(80.0, 60.0), (30.0, 12.0)])),
    (7, _report(470.0, [(55.0, 30.0)])),
    (14, _report(480.0, [(20.0, 5.0)])),  # within 5 %: stable
]


@dataclass
class Files:
    http: httpx.AsyncClient
    admin: httpx.AsyncClient
    world: World
    visits: list[str]


@pytest.fixture
async def files(
    client: httpx.AsyncClient, settings: AdminSettings, keys: Keyring, db_url: str, tmp_path: Path
) -> AsyncIterator[Files]:
    world = await build_world(client, settings)
    visits = [world["v1"]]
    for day, _ in VISITS[1:]:
        made = await client.post(
            "/visits",
            headers=world.headers["admin"],
            json={"robot_id": world["robot1"], "patient_id": world["p1"],
                  "practitioner_id": world["doc1"], "nurse_id": world["nurse1"],
                  "period_start": (T0 + timedelta(days=day)).isoformat()},
        )  # fmt: skip
        visits.append((await ok(made, 201))["id"])
    fs = FileServerSettings(
        workdir=settings.workdir,
        database_url=db_url,
        tls=False,
        storage_url=str(tmp_path / "storage"),
        admin_url="http://admin.test",
    )
    app: FastAPI = create_app(fs, keys)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app, client=("127.0.0.1", 50001))
        async with httpx.AsyncClient(transport=transport, base_url="http://files.test") as http:
            yield Files(http, client, world, visits)


def _bodies() -> list[dict[str, Any]]:
    return [measurement(r, T0 + timedelta(days=d, minutes=5)) for d, r in VISITS]


async def test_progress_from_the_records_equals_the_offline_computation(files: Files) -> None:
    w = files.world
    for visit, body in zip(files.visits, _bodies(), strict=True):
        url = f"/visits/{visit}/wound-measurements"
        await ok(await files.admin.post(url, headers=w.headers["robot1"], json=body), 201)
    r = await files.http.get(f"/patients/{w['p1']}/wound-progress", headers=w.headers["doc1"])
    got = await ok(r)
    offline = series(from_record(v, b) for v, b in zip(files.visits, _bodies(), strict=True))
    stored = [e.pop("stored_prediction") for e in got["series"]]
    assert len(got["series"]) == 3
    for entry, want in zip(got["series"], offline, strict=True):
        assert entry.keys() == want.keys()
        assert entry["visit"] == want["visit"] and entry["measured_at"] == want["measured_at"]
        for key in ("day", "area_mm2", "infected_area_mm2", "infected_volume_mm3"):
            assert entry[key] == pytest.approx(want[key])
        assert entry["change"] == _approx(want["change"])
        assert entry["prediction"] == _approx(want["prediction"])
    # ... and what `telemed wound report --history [[day, mm2], ...] --day D` reports
    # offline for each visit (its "progress": shared.wound.progress.progress)
    days = [float(d) for d, _ in VISITS]
    areas = [r["area_mm2"] for _, r in VISITS]
    for i, entry in enumerate(got["series"][1:], start=2):
        report = progress(days[:i], areas[:i]).to_json()
        assert entry["change"]["area_mm2"]["change"] == pytest.approx(report["change_mm2"])
        assert entry["change"]["area_mm2"]["change_pct"] == pytest.approx(report["change_pct"])
        assert entry["change"]["par_pct"] == pytest.approx(report["par_pct"])
        interval = report["healing_interval_days"]
        if interval is not None:
            report["healing_interval_days"] = [x if math.isfinite(x) else None for x in interval]
        assert {k: entry["prediction"][k] for k in report} == _approx(report)
    first, second, third = got["series"]
    assert first["change"] is None and first["prediction"] is None
    assert first["infected_area_mm2"] == pytest.approx(110.0)
    assert first["infected_volume_mm3"] == pytest.approx(72.0)
    assert second["change"]["area_mm2"]["change"] == pytest.approx(-150.0)
    assert second["change"]["area_mm2"]["change_pct"] == pytest.approx(-150 / 6.2)
    assert second["change"]["infected_volume_mm3"]["change"] == pytest.approx(-42.0)
    assert second["change"]["verdict"] == "improvement"
    assert third["change"]["verdict"] == "stable"
    assert third["change"]["par_pct"] == pytest.approx(100 * (1 - 480 / 620))
    assert third["prediction"]["visits"] == 3 and third["prediction"]["healing_day"] > 0
    assert got["current"] == _approx(third["prediction"])
    # the prediction stored with each visit's measurement: upgraded after each visit
    assert stored[0] is None
    assert stored[1] == _approx(second["prediction"]) and stored[2] == _approx(third["prediction"])
    assert stored[1]["healing_day"] != stored[2]["healing_day"]
    listed = await ok(
        await files.admin.get(
            f"/visits/{files.visits[2]}/wound-measurements", headers=w.headers["doc1"]
        )
    )
    assert listed[0]["prediction"] == _approx(third["prediction"])
    nurse = await files.http.get(f"/patients/{w['p1']}/wound-progress", headers=w.headers["nurse1"])
    assert len((await ok(nurse))["series"]) == 3


def _approx(value: Any) -> Any:
    """pytest.approx over nested dicts and lists of floats (other values compared exactly)."""
    if isinstance(value, dict):
        return {k: _approx(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_approx(v) for v in value]
    if isinstance(value, float):
        return pytest.approx(value)
    return value


async def test_only_the_care_team_reads_it_refusals_audited(files: Files) -> None:
    w = files.world
    body = _bodies()[0]
    await ok(
        await files.admin.post(
            f"/visits/{files.visits[0]}/wound-measurements", headers=w.headers["doc1"], json=body
        ),
        201,
    )
    url = f"/patients/{w['p1']}/wound-progress"
    assert (await files.http.get(url)).status_code == 401
    for who in ("doc2", "nurse2", "admin", "robot1"):
        r = await files.http.get(url, headers=w.headers[who])
        assert r.status_code == 403, (who, r.text)
        assert r.headers["content-type"] == "application/problem+json"
    r = await files.http.get(f"/patients/{uuid.uuid4()}/wound-progress", headers=w.headers["doc1"])
    assert r.status_code in (403, 404)
    got = await ok(await files.http.get(url, headers=w.headers["doc1"]))
    assert len(got["series"]) == 1 and got["current"] is None
    async with files.http._transport.app.state.ctx.sessions() as db:  # type: ignore[attr-defined]
        rows = (
            await db.scalars(select(AuditEvent).where(AuditEvent.entity_type == "WoundMeasurement"))
        ).all()
    denied = {(str(e.actor_id), e.outcome) for e in rows if e.outcome == "denied"}
    assert (w["doc2"], "denied") in denied and (w["nurse2"], "denied") in denied
    reads = [e for e in rows if (e.detail or {}).get("view") == "wound-progress"]
    assert len(reads) == 1 and str(reads[0].patient_id) == w["p1"]
    assert str(reads[0].actor_id) == w["doc1"] and reads[0].outcome == "success"


async def test_a_nurses_measurement_at_the_same_moment_as_the_first(files: Files) -> None:
    """Two measurements of the first visit at the same moment (the robot's, then a nurse's):
    the series, the stored predictions and ``GET /visits/{id}/compare`` all take the same
    one as the visit's (the later in the records' order, ``(measured_at, id)``)."""
    w = files.world
    bodies = _bodies()
    nurse_body = {**bodies[0], "area_mm2": 600.0, "method": "nurse redraw"}
    made = []
    for visit, body, who in (
        (files.visits[0], bodies[0], "robot1"),
        (files.visits[0], nurse_body, "nurse1"),
        (files.visits[1], bodies[1], "robot1"),
        (files.visits[2], bodies[2], "robot1"),
    ):
        url = f"/visits/{visit}/wound-measurements"
        made.append(await ok(await files.admin.post(url, headers=w.headers[who], json=body), 201))
    assert made[0]["measured_at"] == made[1]["measured_at"]
    chosen = max(made[:2], key=lambda m: uuid.UUID(m["id"]))
    first = bodies[0] if chosen is made[0] else nurse_body
    got = await ok(
        await files.http.get(f"/patients/{w['p1']}/wound-progress", headers=w.headers["doc1"])
    )
    assert len(got["series"]) == 3
    assert got["series"][0]["area_mm2"] == pytest.approx(first["area_mm2"])
    assert got["series"][0]["stored_prediction"] is None
    offline = series(
        from_record(v, b) for v, b in zip(files.visits, [first, *bodies[1:]], strict=True)
    )
    for entry, want in zip(got["series"], offline, strict=True):
        stored = entry.pop("stored_prediction")
        assert entry == _approx(want)
        assert stored == _approx(want["prediction"])
    # the viewer's comparison chooses the same measurement of the first visit
    compared = await ok(
        await files.http.get(f"/visits/{files.visits[2]}/compare", headers=w.headers["doc1"])
    )
    points = compared["progress"]["points"]
    assert points[0]["area_mm2"] == pytest.approx(first["area_mm2"])
    for key in ("par_pct", "healing_day", "decay_per_day"):
        assert compared["healing"][key] == pytest.approx(got["current"][key])
