"""The file server's records API on both databases: who may read a visit's media, what
comes back (decoded frames exact inside the ROI), the audit trail, and damaged objects."""

from __future__ import annotations

import hashlib
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from numpy.typing import NDArray
from sqlalchemy import select

from admin.config import AdminSettings
from file_server.app import create_app
from file_server.config import FileServerSettings
from file_server.context import ServerContext
from file_server.storage.local import LocalVolume
from file_server.storage.sealing import seal_object
from shared.codec.composite import CompositeDecoder, CompositeEncoder, planes_image
from shared.codec.lossy import chroma_mask
from shared.db import (
    AuditEvent,
    DistanceMeasurement,
    Encounter,
    EncounterStatus,
    MediaFrame,
    MediaKind,
    MediaSegment,
    SensorReading,
    WoundMeasurement,
)
from shared.security.keys import Keyring
from tests.admin.world import T0, World, build_world

W, H = 64, 48
STREAM = "camera-2"
FIRST_INDEX = 10  # manifest indices need not start at 0
N_FRAMES = 5
EXACT_FRAMES = 4  # frames 0..3 carry an ROI (the mask travels in unit 0 only); frame 4 none
SPLIT = 3  # units 0..2 in one segment, 3..4 in the next
Planes = list[NDArray[np.uint8]]


@dataclass(frozen=True)
class Coded:
    pictures: list[Planes]
    mask: NDArray[np.bool_]
    units: list[bytes]
    keys: list[bool]
    decoded: list[Planes]  # what a decoder makes of the units, in order


@pytest.fixture(scope="module")
def coded() -> Coded:
    rng = np.random.default_rng(7)
    yy, xx = np.mgrid[0:H, 0:W]
    pictures = []
    for k in range(N_FRAMES):
        y = ((xx * 3 + yy * 2 + 9 * k) % 256).astype(np.uint8)
        y = np.clip(y.astype(np.int16) + rng.integers(-6, 7, y.shape), 0, 255).astype(np.uint8)
        u = np.full((H // 2, W // 2), 110 + k, np.uint8)
        v = rng.integers(100, 160, (H // 2, W // 2)).astype(np.uint8)
        pictures.append([y, u, v])
    mask = ((yy - 22) ** 2 / 14**2 + (xx - 30) ** 2 / 20**2) <= 1.0
    enc = CompositeEncoder(W, H, codec="x264", qp=40, gop=60, bframes=0)
    units = []
    for k, planes in enumerate(pictures):
        units += enc.encode(planes, mask if k < EXACT_FRAMES else None)
    units += enc.flush()
    assert [u.frame for u in units] == list(range(N_FRAMES))
    dec = CompositeDecoder()
    decoded = [dec.decode(u.data).planes for u in units]
    return Coded(pictures, mask, [u.data for u in units], [u.key for u in units], decoded)


async def _store_stream(
    ctx: ServerContext, visit_id: uuid.UUID, coded: Coded, start: datetime
) -> list[str]:
    """Seal the units into two segments as the recorder does; the objects' keys."""
    groups = [list(range(SPLIT)), list(range(SPLIT, N_FRAMES))]
    keys = []
    async with ctx.sessions() as db:
        for sequence, group in enumerate(groups, start=1):
            seg_id = uuid.uuid4()
            plaintext = b"".join(coded.units[i] for i in group)
            key = f"visits/{visit_id}/{STREAM}/{sequence:08d}-{seg_id.hex}.tso"
            await ctx.store.put(
                key, seal_object(ctx.keys.kek, str(seg_id), str(visit_id), plaintext)
            )
            db.add(
                MediaSegment(
                    id=seg_id,
                    encounter_id=visit_id,
                    kind=MediaKind.video,
                    stream=STREAM,
                    sequence=sequence,
                    codec="composite-x264",
                    container="tso",
                    starts_at=start + timedelta(seconds=group[0] / 30),
                    ends_at=start + timedelta(seconds=group[-1] / 30),
                    storage_key=key,
                    size_bytes=len(plaintext),
                    sha256=hashlib.sha256(plaintext).hexdigest(),
                )
            )
            await db.flush()
            offset = 0
            for i in group:
                db.add(
                    MediaFrame(
                        segment_id=seg_id,
                        encounter_id=visit_id,
                        stream=STREAM,
                        frame_index=FIRST_INDEX + i,
                        captured_at=start + timedelta(seconds=i / 30),
                        sha256=hashlib.sha256(coded.units[i]).hexdigest(),
                        live=True,
                        rtp_timestamp=i * 3000,
                        byte_offset=offset,
                        size_bytes=len(coded.units[i]),
                        is_keyframe=coded.keys[i],
                    )
                )
                offset += len(coded.units[i])
            keys.append(key)
        await db.commit()
    return keys


async def _add_records(ctx: ServerContext, w: World) -> dict[str, str]:
    """Measurements of v1, and two earlier visits of p1: one with media, one later without."""
    v1, p1 = uuid.UUID(w["v1"]), uuid.UUID(w["p1"])
    ids: dict[str, str] = {}
    async with ctx.sessions() as db:
        db.add(
            DistanceMeasurement(
                encounter_id=v1,
                measured_at=T0 + timedelta(seconds=5),
                distance_mm=301.5,
                interval_low_mm=300.9,
                interval_high_mm=302.1,
                confidence=0.99,
                method="laser-4cam",
                per_camera_mm=[301.0, 301.4, 301.8, 301.9],
            )
        )
        db.add(
            WoundMeasurement(
                encounter_id=v1,
                measured_at=T0 + timedelta(seconds=6),
                area_mm2=412.0,
                projected_area_mm2=400.0,
                length_mm=30.0,
                width_mm=18.0,
                perimeter_mm=80.0,
                redness=21.0,
                infection_grade=1,
                tissue_fractions={"granulation": 0.8, "slough": 0.2},
                method="seg-v1",
            )
        )
        db.add(
            SensorReading(
                patient_id=p1,
                encounter_id=v1,
                measured_at=T0 + timedelta(seconds=7),
                code="heart-rate",
                value=72.0,
                unit="/min",
            )
        )
        for name, days in (("with_media", 14), ("without_media", 7)):
            visit = Encounter(
                id=uuid.uuid4(),
                robot_id=uuid.UUID(w["robot1"]),
                patient_id=p1,
                practitioner_id=uuid.UUID(w["doc1"]),
                nurse_id=uuid.UUID(w["nurse1"]),
                status=EncounterStatus.completed,
                period_start=T0 - timedelta(days=days),
            )
            db.add(visit)
            ids[name] = str(visit.id)
        await db.flush()
        db.add(
            MediaSegment(
                encounter_id=uuid.UUID(ids["with_media"]),
                kind=MediaKind.sensor,
                stream="sensors",
                sequence=1,
                codec="json",
                starts_at=T0 - timedelta(days=14),
                storage_key=f"visits/{ids['with_media']}/sensors/00000001.tso",
                size_bytes=0,
                sha256=hashlib.sha256(b"").hexdigest(),
            )
        )
        await db.commit()
    return ids


@dataclass
class Server:
    http: httpx.AsyncClient
    admin: httpx.AsyncClient
    ctx: ServerContext
    world: World
    objects: list[str]
    earlier: dict[str, str]

    def h(self, who: str) -> dict[str, str]:
        return self.world.headers[who]


@pytest.fixture
async def server(
    client: httpx.AsyncClient,
    settings: AdminSettings,
    keys: Keyring,
    db_url: str,
    tmp_path: Path,
    coded: Coded,
) -> AsyncIterator[Server]:
    world = await build_world(client, settings)
    fs_settings = FileServerSettings(
        workdir=settings.workdir,
        database_url=db_url,
        tls=False,
        storage_url=str(tmp_path / "storage"),
        admin_url="http://admin.test",
    )
    app: FastAPI = create_app(fs_settings, keys)
    async with app.router.lifespan_context(app):
        ctx: ServerContext = app.state.ctx
        objects = await _store_stream(ctx, uuid.UUID(world["v1"]), coded, T0)
        earlier = await _add_records(ctx, world)
        transport = httpx.ASGITransport(app=app, client=("127.0.0.1", 50001))
        async with httpx.AsyncClient(transport=transport, base_url="http://files.test") as http:
            yield Server(http, client, ctx, world, objects, earlier)


def _y4m(data: bytes) -> tuple[str, Planes]:
    nl = data.index(b"\n")
    header = data[:nl].decode()
    fields = {t[0]: t[1:] for t in header.split()[1:]}
    w, h = int(fields["W"]), int(fields["H"])
    assert data[nl + 1 : nl + 7] == b"FRAME\n"
    pos = nl + 7
    y = np.frombuffer(data, np.uint8, w * h, pos).reshape(h, w)
    pos += w * h
    u = np.frombuffer(data, np.uint8, w * h // 4, pos).reshape(h // 2, w // 2)
    pos += w * h // 4
    v = np.frombuffer(data, np.uint8, w * h // 4, pos).reshape(h // 2, w // 2)
    assert pos + w * h // 4 == len(data)
    return header, [y, u, v]


def _png(data: bytes, flags: int = cv2.IMREAD_UNCHANGED) -> NDArray[np.uint8]:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    assert image is not None
    return np.asarray(image, np.uint8)


def _frame_url(s: Server, index: int, tail: str = "") -> str:
    return f"/visits/{s.world['v1']}/streams/{STREAM}/frames/{index}{tail}"


async def test_care_team_reads_the_visit(server: Server, coded: Coded) -> None:
    s, v1 = server, server.world["v1"]
    r = await s.http.get(f"/visits/{v1}", headers=s.h("doc1"))
    assert r.status_code == 200, r.text
    show = r.json()
    assert show["visit"]["id"] == v1 and show["visit"]["patient_id"] == s.world["p1"]
    assert show["visit"]["status"] == "completed" and show["visit"]["duration_s"] == 900
    assert show["streams"] == [
        {
            "stream": STREAM,
            "frames": N_FRAMES,
            "first_index": FIRST_INDEX,
            "last_index": FIRST_INDEX + N_FRAMES - 1,
            "key_frames": sum(coded.keys),
            "started_at": "2027-03-01T09:00:00Z",
            "ended_at": "2027-03-01T09:00:00.133333Z",
        }
    ]
    (dist,) = show["distance"]
    assert dist["distance_mm"] == 301.5 and dist["interval_mm"] == [300.9, 302.1]
    assert dist["confidence"] == 0.99 and dist["method"] == "laser-4cam"
    assert show["wound"][0]["area_mm2"] == 412.0
    assert show["sensors"][0]["code"] == "heart-rate"
    assert show["previous_visit"] == s.earlier["with_media"]  # the later one has no media
    nurse = await s.http.get(f"/visits/{v1}", headers=s.h("nurse1"))
    assert nurse.status_code == 200 and nurse.json()["streams"] == show["streams"]

    m = await s.http.get(f"/visits/{v1}/manifest", headers=s.h("doc1"))
    assert m.status_code == 200
    (stream,) = m.json()["streams"]
    assert stream["stream"] == STREAM
    assert [f["index"] for f in stream["frames"]] == list(
        range(FIRST_INDEX, FIRST_INDEX + N_FRAMES)
    )
    assert [f["sha256"] for f in stream["frames"]] == [
        hashlib.sha256(u).hexdigest() for u in coded.units
    ]
    assert stream["frames"][0]["key"] is True

    for i in (0, 2, N_FRAMES - 1):
        r = await s.http.get(f"/visits/{v1}/streams/{STREAM}/units/{FIRST_INDEX + i}",
                             headers=s.h("doc1"))  # fmt: skip
        assert r.status_code == 200 and r.content == coded.units[i]
        assert r.headers["content-type"] == "application/octet-stream"


async def test_frames_are_exact_inside_the_roi(server: Server, coded: Coded) -> None:
    s = server
    cmask = chroma_mask(coded.mask)
    for i in range(N_FRAMES):
        index = FIRST_INDEX + i
        r = await s.http.get(
            _frame_url(s, index), headers={**s.h("doc1"), "Accept": "video/x-yuv4mpeg"}
        )
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "video/x-yuv4mpeg"
        header, planes = _y4m(r.content)
        assert f"W{W} H{H}" in header and "C420jpeg" in header and "F30:1" in header
        for got, want in zip(planes, coded.decoded[i], strict=True):
            assert np.array_equal(got, want)  # the decoded planes, exactly
        exact = i < EXACT_FRAMES
        assert r.headers["x-roi-exact"] == ("true" if exact else "false")
        assert r.headers["x-captured-at"].startswith("2027-03-01T09:00:00")
        if exact:
            src = coded.pictures[i]
            assert np.array_equal(planes[0][coded.mask], src[0][coded.mask])
            assert np.array_equal(planes[1][cmask], src[1][cmask])
            assert np.array_equal(planes[2][cmask], src[2][cmask])
            assert not np.array_equal(planes[0], src[0])  # the rest is lossy
        roi = await s.http.get(_frame_url(s, index, "/roi.png"), headers=s.h("doc1"))
        assert roi.status_code == 200 and roi.headers["content-type"] == "image/png"
        mask = _png(roi.content)
        assert mask.shape == (H, W) and set(np.unique(mask)) <= {0, 255}
        assert np.array_equal(mask == 255, coded.mask if exact else np.zeros((H, W), bool))
    png = await s.http.get(_frame_url(s, FIRST_INDEX + 2), headers=s.h("nurse1"))
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    rgb = cv2.cvtColor(_png(png.content), cv2.COLOR_BGR2RGB)
    assert np.array_equal(rgb, planes_image(coded.decoded[2], rgb=True))
    y4m = await s.http.get(_frame_url(s, FIRST_INDEX + 1), params={"format": "y4m"},
                           headers=s.h("doc1"))  # fmt: skip
    assert y4m.content.startswith(b"YUV4MPEG2 ")


async def test_who_may_not(server: Server) -> None:
    s, v1 = server, server.world["v1"]
    paths = [
        f"/visits/{v1}",
        f"/visits/{v1}/manifest",
        _frame_url(s, FIRST_INDEX),
        _frame_url(s, FIRST_INDEX, "/roi.png"),
        f"/visits/{v1}/streams/{STREAM}/units/{FIRST_INDEX}",
    ]
    for path in paths:
        assert (await s.http.get(path)).status_code == 401, path
        for who, status in (("doc2", 404), ("nurse2", 404), ("admin", 403), ("robot1", 403)):
            r = await s.http.get(path, headers=s.h(who))
            assert r.status_code == status, (who, path, r.text)
            assert r.headers["content-type"] == "application/problem+json"
    missing = await s.http.get(f"/visits/{uuid.uuid4()}", headers=s.h("doc1"))
    assert missing.status_code == 404
    r = await s.http.get(_frame_url(s, FIRST_INDEX + 99), headers=s.h("doc1"))
    assert r.status_code == 404 and r.json()["type"] == "urn:telemed:problem:not-found"
    bad = f"/visits/{v1}/streams/camera-5/frames/{FIRST_INDEX}"
    r = await s.http.get(bad, headers=s.h("doc1"))
    assert r.status_code == 422 and r.json()["type"] == "urn:telemed:problem:validation"


async def test_audit_entries_carry_the_patient(server: Server) -> None:
    s, v1 = server, server.world["v1"]
    assert (await s.http.get(f"/visits/{v1}", headers=s.h("doc1"))).status_code == 200
    assert (await s.http.get(_frame_url(s, FIRST_INDEX + 1), headers=s.h("doc1"))).is_success
    assert (await s.http.get(f"/visits/{v1}", headers=s.h("doc2"))).status_code == 404
    async with s.ctx.sessions() as db:
        rows = (await db.scalars(select(AuditEvent).where(AuditEvent.entity_type == "Media"))).all()
    got: list[tuple[Any, ...]] = [
        (str(e.actor_id), e.outcome, (e.detail or {}).get("view")) for e in rows
    ]
    assert (s.world["doc1"], "success", "visit") in got
    assert (s.world["doc1"], "success", "frame") in got
    assert (s.world["doc2"], "denied", None) in got
    assert all(str(e.patient_id) == s.world["p1"] and e.entity_id == v1 for e in rows)


async def test_break_glass_is_flagged(server: Server) -> None:
    s = server
    reason = "patient collapsed, treating physician unreachable"
    r = await s.admin.post(
        f"/patients/{s.world['p1']}/break-glass", headers=s.h("doc2"), json={"reason": reason}
    )
    assert r.status_code == 201, r.text
    assert (await s.http.get(_frame_url(s, FIRST_INDEX), headers=s.h("doc2"))).status_code == 200
    async with s.ctx.sessions() as db:
        (entry,) = (
            await db.scalars(
                select(AuditEvent).where(
                    AuditEvent.entity_type == "Media",
                    AuditEvent.actor_id == uuid.UUID(s.world["doc2"]),
                )
            )
        ).all()
    assert entry.break_glass and entry.reason == reason and str(entry.patient_id) == s.world["p1"]


async def test_damaged_object_is_never_served(server: Server) -> None:
    s, v1 = server, server.world["v1"]
    store = s.ctx.store
    assert isinstance(store, LocalVolume)
    path = store.objects / s.objects[0]
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x10
    path.write_bytes(bytes(data))
    for url in (
        _frame_url(s, FIRST_INDEX + 1),
        _frame_url(s, FIRST_INDEX + 1, "/roi.png"),
        f"/visits/{v1}/streams/{STREAM}/units/{FIRST_INDEX}",
    ):
        r = await s.http.get(url, headers=s.h("doc1"))
        assert r.status_code == 500, url
        problem = r.json()
        assert problem["type"] == "urn:telemed:problem:integrity"
        assert "integrity" in problem["detail"] and "not served" in problem["detail"]
    # the other segment still serves; its frames decode from their own key unit only if
    # they have one, so read the raw unit
    r = await s.http.get(
        f"/visits/{v1}/streams/{STREAM}/units/{FIRST_INDEX + SPLIT}", headers=s.h("doc1")
    )
    assert r.status_code == 200
    async with s.ctx.sessions() as db:
        failed = (await db.scalars(select(AuditEvent).where(AuditEvent.outcome == "failure"))).all()
    assert failed and all(str(e.patient_id) == s.world["p1"] for e in failed)
