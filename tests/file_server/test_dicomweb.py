"""The file server's DICOMweb face on both databases: files stored through STOW-RS are found
through QIDO-RS (its filters, paging, the caller's patients only: another physician's are
never matched, a break-glass grant shows them flagged), retrieved through WADO-RS byte for
byte as ``multipart/related`` (parsed here with the standard library's ``email``, not the
server's own code), their metadata the data sets pydicom reads; refusals are problem JSON
(406 for an Accept it cannot serve, 400 for a malformed query, 404 unknown, 403 another's);
every access audited under the patient. Last, ``dicomweb-client`` (a standard DICOMweb
client) stores, searches and retrieves through a real server on loopback."""

from __future__ import annotations

import asyncio
import base64
import email.parser
import email.policy
import io
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi import FastAPI
from pydicom import dcmread
from pydicom.dataset import Dataset
from pydicom.uid import generate_uid
from sqlalchemy import select

from admin.config import AdminSettings
from file_server.app import create_app
from file_server.config import FileServerSettings
from file_server.context import ServerContext
from file_server.storage.local import LocalVolume
from shared.db import AuditEvent
from shared.security.keys import Keyring
from tests.admin.world import World, build_world
from tests.file_server.live_server import listening_socket
from tests.file_server.test_radiology_api import _related, make_dicom

PROBLEM = "application/problem+json"
DICOM_JSON = "application/dicom+json"
EXPLICIT_LE = "1.2.840.10008.1.2.1"
IMPLICIT_LE = "1.2.840.10008.1.2"


@dataclass
class Web:
    app: FastAPI
    http: httpx.AsyncClient
    admin: httpx.AsyncClient
    ctx: ServerContext
    world: World

    def h(self, who: str, **extra: str) -> dict[str, str]:
        return {**self.world.headers[who], **extra}


@pytest.fixture
async def web(
    client: httpx.AsyncClient, settings: AdminSettings, keys: Keyring, db_url: str,
    tmp_path: Path,
) -> AsyncIterator[Web]:  # fmt: skip
    """The admin app and a file server (in-process), the world of :func:`build_world`."""
    world = await build_world(client, settings)
    fs_settings = FileServerSettings(
        workdir=settings.workdir, database_url=db_url, tls=False,
        storage_url=str(tmp_path / "storage"), admin_url="http://admin.test",
    )  # fmt: skip
    app = create_app(fs_settings, keys)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app, client=("127.0.0.1", 50001))
        async with httpx.AsyncClient(transport=transport, base_url="http://files.test") as http:
            yield Web(app, http, client, app.state.ctx, world)


async def _stow(w: Web, who: str, *files: bytes) -> dict[str, Any]:
    body, ctype = _related(*files)
    r = await w.http.post("/studies", headers=w.h(who, **{"Content-Type": ctype}), content=body)
    assert r.status_code == 200, r.text
    answer: dict[str, Any] = r.json()
    return answer


def _parts(response: httpx.Response) -> list[tuple[str, bytes]]:
    """A ``multipart/related`` answer's parts (content type, bytes), by the stdlib."""
    ctype = response.headers["content-type"]
    assert ctype.startswith('multipart/related; type="application/dicom"'), ctype
    head = f"Content-Type: {ctype}\r\nMIME-Version: 1.0\r\n\r\n".encode()
    message = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(head + response.content)
    assert message.is_multipart() and not message.defects, message.defects
    parts = []
    for part in message.iter_parts():
        payload = part.get_payload(decode=True)
        assert isinstance(payload, bytes)
        parts.append((str(part.get_content_type()), payload))
    return parts


def _value(item: dict[str, Any], tag: str) -> Any:
    values = item[tag].get("Value", [])
    return values[0] if len(values) == 1 else values


@dataclass
class Stored:
    a: str  # study A (20270215): series a1 (CT, instances 1, 2) and a2 (MR, instance 1)
    a1: str
    a2: str
    b: str  # study B (20260101): one CT
    foreign: str  # p2's study (doc2's patient)
    files: dict[str, bytes]  # by SOP instance UID


async def _store_world(w: Web) -> Stored:
    a, a1, a2, b = generate_uid(), generate_uid(), generate_uid(), generate_uid()
    first = make_dicom(study=a, SeriesInstanceUID=a1, InstanceNumber=1)
    second = make_dicom(study=a, SeriesInstanceUID=a1, InstanceNumber=2)
    mr = make_dicom(study=a, SeriesInstanceUID=a2, Modality="MR", SeriesNumber=2,
                    StudyDescription="MR knee")  # fmt: skip
    earlier = make_dicom(study=b, StudyDate="20260101", StudyDescription="CT abdomen")
    foreign_study = generate_uid()
    foreign = make_dicom("MRN-p2", study=foreign_study, PatientName="Family-p2^Given-p2")
    await _stow(w, "doc1", second, first, mr)
    await _stow(w, "nurse1", earlier)  # the escorting nurse stores too
    await _stow(w, "doc2", foreign)
    files = {str(dcmread(io.BytesIO(f)).SOPInstanceUID): f
             for f in (first, second, mr, earlier, foreign)}  # fmt: skip
    return Stored(a, a1, a2, b, foreign_study, files)


async def _qido(w: Web, path: str, who: str = "doc1", **params: Any) -> httpx.Response:
    return await w.http.get(path, params=params, headers=w.h(who))


async def _found(w: Web, path: str, tag: str, who: str = "doc1", **params: Any) -> list[Any]:
    r = await _qido(w, path, who, **params)
    if r.status_code == 204:
        assert r.content == b""
        return []
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == DICOM_JSON
    return [_value(item, tag) for item in r.json()]


STUDY, SERIES, SOP = "0020000D", "0020000E", "00080018"


async def test_qido_finds_only_the_callers_studies(web: Web) -> None:
    w = web
    s = await _store_world(w)
    r = await _qido(w, "/studies")
    assert r.status_code == 200 and r.headers["content-type"] == DICOM_JSON
    studies = r.json()
    assert [_value(i, STUDY) for i in studies] == [s.b, s.a]  # by study date
    b, a = studies
    assert _value(a, "00100020") == "MRN-p1" and _value(a, "00080020") == "20270215"
    assert _value(a, "00100010") == {"Alphabetic": "Family-p1^Given-p1"}
    assert a["00100010"]["vr"] == "PN" and a[STUDY]["vr"] == "UI"
    assert _value(a, "00080061") == ["CT", "MR"] and a["00080061"]["vr"] == "CS"
    assert _value(a, "00201206") == 2 and _value(a, "00201208") == 3
    assert _value(b, "00201208") == 1 and _value(b, "00081030") == "CT abdomen"
    assert _value(a, "00081190").endswith(f"/studies/{s.a}")
    assert all(len(tag) == 8 and tag == tag.upper() for tag in a)

    # another physician's patient: never matched, by any key
    assert s.foreign not in await _found(w, "/studies", STUDY, "nurse1")
    assert await _found(w, "/studies", STUDY, PatientID="MRN-p2") == []
    assert await _found(w, "/studies", STUDY, StudyInstanceUID=s.foreign) == []
    assert await _found(w, f"/studies/{s.foreign}/series", SERIES) == []
    assert await _found(w, f"/studies/{s.foreign}/instances", SOP) == []
    assert await _found(w, "/studies", STUDY, "doc2") == [s.foreign]
    assert await _found(w, "/studies", STUDY, "nurse2") == []

    # the filters
    assert await _found(w, "/studies", STUDY, PatientID="MRN-p1") == [s.b, s.a]
    assert await _found(w, "/studies", STUDY, PatientID="MRN-p?") == [s.b, s.a]
    assert await _found(w, "/studies", STUDY, PatientID="MRN-p") == []
    assert await _found(w, "/studies", STUDY, StudyDate="20270101-") == [s.a]
    assert await _found(w, "/studies", STUDY, StudyDate="-20261231") == [s.b]
    assert await _found(w, "/studies", STUDY, StudyDate="20260101") == [s.b]
    assert await _found(w, "/studies", STUDY, StudyDate="20260102-20270214") == []
    assert await _found(w, "/studies", STUDY, ModalitiesInStudy="MR") == [s.a]
    assert await _found(w, "/studies", STUDY, ModalitiesInStudy="US,CT") == [s.b, s.a]
    assert await _found(w, "/studies", STUDY, StudyDescription="CT*") == [s.b, s.a]
    assert await _found(w, "/studies", STUDY, StudyDescription="*abdomen") == [s.b]
    assert await _found(w, "/studies", STUDY, **{"0020000D": f"{s.a},{s.foreign}"}) == [s.a]
    assert await _found(w, "/studies", STUDY, limit=1) == [s.b]
    assert await _found(w, "/studies", STUDY, limit=1, offset=1) == [s.a]
    assert await _found(w, "/studies", STUDY, offset=2) == []
    assert await _found(w, "/studies", STUDY, includefield="all") == [s.b, s.a]
    assert await _found(w, "/studies", STUDY, includefield="00100010,StudyTime") == [s.b, s.a]
    ignored = await _qido(w, "/studies", PatientName="Family*", fuzzymatching="true")
    assert ignored.status_code == 200 and "PatientName" in ignored.headers["warning"]

    series = (await _qido(w, f"/studies/{s.a}/series")).json()
    assert [_value(i, SERIES) for i in series] == [s.a1, s.a2]
    assert [_value(i, "00080060") for i in series] == ["CT", "MR"]
    assert [_value(i, "00201209") for i in series] == [2, 1]
    assert _value(series[1], "00081190").endswith(f"/studies/{s.a}/series/{s.a2}")
    assert await _found(w, f"/studies/{s.a}/series", SERIES, Modality="MR") == [s.a2]
    assert await _found(w, f"/studies/{s.a}/series", SERIES, SeriesInstanceUID=s.a2) == [s.a2]
    assert await _found(w, f"/studies/{s.b}/series", SERIES, SeriesInstanceUID=s.a2) == []

    instances = (await _qido(w, f"/studies/{s.a}/series/{s.a1}/instances")).json()
    assert [_value(i, "00200013") for i in instances] == [1, 2]
    first = instances[0]
    sop = _value(first, SOP)
    assert dcmread(io.BytesIO(s.files[sop])).InstanceNumber == 1
    assert _value(first, "00080016") == "1.2.840.10008.5.1.4.1.1.2"
    assert _value(first, "00083002") == EXPLICIT_LE
    assert _value(first, "00081190").endswith(f"/studies/{s.a}/series/{s.a1}/instances/{sop}")
    every = await _found(w, f"/studies/{s.a}/instances", SOP)
    assert len(every) == 3 and set(every) <= set(s.files)
    assert await _found(w, f"/studies/{s.a}/instances", SOP, Modality="MR") == [
        _value(i, SOP) for i in (await _qido(w, f"/studies/{s.a}/series/{s.a2}/instances")).json()
    ]
    assert await _found(w, f"/studies/{s.a}/instances", SOP, SOPInstanceUID=sop) == [sop]

    async with w.ctx.sessions() as db:
        events = (
            await db.scalars(
                select(AuditEvent).where(AuditEvent.entity_type == "RadiologyInstance")
            )
        ).all()
    views = {(str(e.actor_id), str(e.patient_id), (e.detail or {}).get("view")) for e in events}
    assert (w.world["doc1"], w.world["p1"], "qido-study") in views
    assert (w.world["doc1"], w.world["p1"], "qido-series") in views
    assert (w.world["doc1"], w.world["p1"], "qido-instance") in views
    assert (w.world["doc2"], w.world["p2"], "qido-study") in views
    assert not any(a == w.world["doc1"] and p == w.world["p2"] for a, p, _ in views)


async def test_malformed_queries_are_problems(web: Web) -> None:
    w = web
    s = await _store_world(w)
    bad = [
        ("/studies", {"StudyInstanceUID": "not-a-uid"}, 400),
        ("/studies", {"StudyInstanceUID": "1.02.3"}, 400),
        ("/studies", {"StudyDate": "2027"}, 400),
        ("/studies", {"StudyDate": "20271301"}, 400),
        ("/studies", {"StudyDate": "20270101-2027"}, 400),
        ("/studies", {"StudyDate": "-"}, 400),
        ("/studies", {"limit": "abc"}, 400),
        ("/studies", {"limit": "0"}, 400),
        ("/studies", {"limit": "99999999999999999999"}, 400),
        ("/studies", {"offset": "-1"}, 400),
        ("/studies", {"NoSuchAttribute": "1"}, 400),
        ("/studies", {"includefield": "NoSuchAttribute"}, 400),
        ("/studies", {"fuzzymatching": "maybe"}, 400),
        ("/studies", {"PatientID": "x", "00100020": "y"}, 400),
        ("/studies/not-a-uid/series", {}, 422),
        (f"/studies/{s.a}/series/1..2/instances", {}, 422),
        (f"/studies/{s.a}/series/{s.a1}/instances/{'1' * 65}", {}, 422),
    ]
    for path, params, status in bad:
        r = await _qido(w, path, **params)
        assert r.status_code == status, (path, params, r.text)
        assert r.headers["content-type"] == PROBLEM, (path, params)
    for accept in ("application/dicom+xml", "multipart/related; type=application/dicom+xml"):
        r = await w.http.get("/studies", headers=w.h("doc1", Accept=accept))
        assert r.status_code == 406 and r.headers["content-type"] == PROBLEM, accept
    for accept in ("application/dicom+json", "application/json", "application/*", "*/*"):
        r = await w.http.get("/studies", headers=w.h("doc1", Accept=accept))
        assert r.status_code == 200, accept
    for raw in ("?%ff=%fe", "?limit=%00", "?=&&=x", "?PatientID=%C3%28", "?StudyDate=%ZZ"):
        r = await w.http.get("/studies" + raw, headers=w.h("doc1"))
        assert r.status_code in (200, 204, 400), (raw, r.status_code, r.text)
        assert r.status_code != 400 or r.headers["content-type"] == PROBLEM
    assert (await w.http.get("/studies")).status_code == 401
    for who in ("admin", "robot1"):
        r = await _qido(w, "/studies", who)
        assert r.status_code == 403 and r.headers["content-type"] == PROBLEM


def _instance_url(s: Stored, sop: str) -> str:
    ds = dcmread(io.BytesIO(s.files[sop]))
    return f"/studies/{ds.StudyInstanceUID}/series/{ds.SeriesInstanceUID}/instances/{sop}"


def _sop_of(data: bytes) -> str:
    return str(dcmread(io.BytesIO(data)).SOPInstanceUID)


async def test_wado_retrieves_byte_for_byte(web: Web) -> None:
    w = web
    s = await _store_world(w)
    mine = [sop for sop, f in s.files.items() if b"MRN-p1" in f]
    for sop in mine:
        r = await w.http.get(_instance_url(s, sop), headers=w.h("doc1"))
        assert r.status_code == 200, r.text
        ((ctype, data),) = _parts(r)
        assert ctype == "application/dicom" and data == s.files[sop]
    sop = mine[0]
    url = _instance_url(s, sop)
    served = (
        'multipart/related; type="application/dicom"',
        f'multipart/related; type="application/dicom"; transfer-syntax={EXPLICIT_LE}',
        'multipart/related; type="application/dicom"; transfer-syntax=*',
        f'multipart/related; type="application/dicom"; transfer-syntax={IMPLICIT_LE}, '
        f'multipart/related; type="application/dicom"; transfer-syntax={EXPLICIT_LE}',
        "multipart/related; type=application/dicom; q=0.5",
        'multipart/related; type="*/*"',
        "*/*",
    )
    for accept in served:
        r = await w.http.get(url, headers=w.h("doc1", Accept=accept))
        assert r.status_code == 200, (accept, r.text)
        assert [d for _, d in _parts(r)] == [s.files[sop]], accept
    for accept in (
        f'multipart/related; type="application/dicom"; transfer-syntax={IMPLICIT_LE}',
        "application/dicom+xml",
        "image/jpeg",
        'multipart/related; type="application/octet-stream"',
        'multipart/related; type="application/dicom"; q=0',
    ):
        r = await w.http.get(url, headers=w.h("doc1", Accept=accept))
        assert r.status_code == 406, (accept, r.status_code)
        assert r.headers["content-type"] == PROBLEM
        assert r.json()["type"] == "urn:telemed:problem:not-acceptable"

    series = await w.http.get(f"/studies/{s.a}/series/{s.a1}", headers=w.h("nurse1"))
    got = [d for _, d in _parts(series)]
    assert [dcmread(io.BytesIO(d)).InstanceNumber for d in got] == [1, 2]
    assert all(d == s.files[_sop_of(d)] for d in got)
    study = await w.http.get(f"/studies/{s.a}", headers=w.h("doc1"))
    assert sorted(_sop_of(d) for _, d in _parts(study)) == sorted(
        sop for sop, f in s.files.items() if dcmread(io.BytesIO(f)).StudyInstanceUID == s.a
    )

    # unknown 404, another physician's patient 403 (audited as denied under the patient)
    for path in (f"/studies/{generate_uid()}", f"/studies/{s.a}/series/{generate_uid()}",
                 f"/studies/{s.a}/series/{s.a1}/instances/{generate_uid()}",
                 f"/studies/{generate_uid()}/metadata"):  # fmt: skip
        r = await w.http.get(path, headers=w.h("doc1"))
        assert r.status_code == 404 and r.headers["content-type"] == PROBLEM, path
    for who in ("doc2", "nurse2"):
        for path in (url, f"/studies/{s.a}", f"{url}/metadata", f"/studies/{s.a}/metadata"):
            r = await w.http.get(path, headers=w.h(who))
            assert r.status_code == 403 and r.headers["content-type"] == PROBLEM, (who, path)
    async with w.ctx.sessions() as db:
        events = (
            await db.scalars(
                select(AuditEvent).where(AuditEvent.entity_type == "RadiologyInstance")
            )
        ).all()
    denied = {(str(e.actor_id), str(e.patient_id)) for e in events if e.outcome == "denied"}
    assert denied == {(w.world["doc2"], w.world["p1"]), (w.world["nurse2"], w.world["p1"])}
    reads = [e for e in events if (e.detail or {}).get("view") == "wado-retrieve"]
    assert {str(e.patient_id) for e in reads} == {w.world["p1"]}
    shown = sum((e.detail or {})["count"] for e in reads if str(e.actor_id) == w.world["doc1"])
    assert shown == len(mine) + len(served) + 3  # each, one again per Accept, the study


def _drop_bulk(ds: Dataset) -> dict[str, Any]:
    """The data set pydicom reads, as DICOM JSON with binary values inline (for comparing)."""
    out: dict[str, Any] = ds.to_json_dict(bulk_data_threshold=10**9)
    return out


async def test_metadata_is_what_pydicom_reads(web: Web) -> None:
    w = web
    s = await _store_world(w)
    sop = next(sop for sop, f in s.files.items() if b"MR knee" in f)
    r = await w.http.get(f"{_instance_url(s, sop)}/metadata", headers=w.h("doc1"))
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == DICOM_JSON
    (meta,) = r.json()
    ds = dcmread(io.BytesIO(s.files[sop]))
    assert set(meta) == {f"{int(e.tag):08X}" for e in ds} - {"7FE00010"}  # pixel data: bulk
    back = Dataset.from_json(meta)
    for elem in ds:
        if elem.tag == 0x7FE00010:
            continue
        assert back[elem.tag].VR == elem.VR, elem.keyword
        assert back[elem.tag].value == elem.value, elem.keyword
    assert meta["00100020"] == {"vr": "LO", "Value": ["MRN-p1"]}
    assert meta["00080060"] == {"vr": "CS", "Value": ["MR"]}
    assert meta["00280010"] == {"vr": "US", "Value": [12]}
    series = await w.http.get(f"/studies/{s.a}/series/{s.a1}/metadata", headers=w.h("doc1"))
    assert [m["00200013"]["Value"][0] for m in series.json()] == [1, 2]
    study = await w.http.get(f"/studies/{s.a}/metadata",
                             headers=w.h("doc1", Accept="application/dicom+json"))  # fmt: skip
    assert {m[SOP]["Value"][0] for m in study.json()} == {
        u for u, f in s.files.items() if dcmread(io.BytesIO(f)).StudyInstanceUID == s.a
    }
    multipart = 'multipart/related; type="application/dicom"'
    r = await w.http.get(f"{_instance_url(s, sop)}/metadata", headers=w.h("doc1", Accept=multipart))
    assert r.status_code == 406 and r.headers["content-type"] == PROBLEM
    inline = base64.b64encode(ds.PixelData).decode()
    assert inline not in r.text and inline not in study.text


async def test_break_glass_shows_the_patient_flagged(web: Web) -> None:
    w = web
    s = await _store_world(w)
    assert s.a not in await _found(w, "/studies", STUDY, "doc2")
    reason = "emergency: treating physician unreachable"
    grant = await w.admin.post(f"/patients/{w.world['p1']}/break-glass", headers=w.h("doc2"),
                               json={"reason": reason})  # fmt: skip
    assert grant.status_code == 201, grant.text
    found = await _found(w, "/studies", STUDY, "doc2")
    assert found[0] == s.b and sorted(found[1:]) == sorted([s.a, s.foreign])  # same date
    sop = next(iter(s.files))
    r = await w.http.get(_instance_url(s, sop), headers=w.h("doc2"))
    assert r.status_code == 200 and _parts(r)[0][1] == s.files[sop]
    async with w.ctx.sessions() as db:
        flagged = (
            await db.scalars(
                select(AuditEvent).where(
                    AuditEvent.entity_type == "RadiologyInstance",
                    AuditEvent.actor_id == uuid.UUID(w.world["doc2"]),
                    AuditEvent.break_glass.is_(True),
                )
            )
        ).all()
    assert {(e.detail or {}).get("view") for e in flagged} == {"qido-study", "wado-retrieve"}
    assert {str(e.patient_id) for e in flagged} == {w.world["p1"]}
    assert {e.reason for e in flagged} == {reason}


@pytest.mark.parametrize("backend", ["sqlite"])
async def test_dicomweb_client_round_trip(web: Web) -> None:
    """``dicomweb-client`` against the server on loopback: STOW-RS, QIDO-RS, WADO-RS."""
    from dicomweb_client.api import DICOMwebClient

    w = web
    sock = listening_socket()
    port = int(sock.getsockname()[1])
    config = uvicorn.Config(w.app, host="127.0.0.1", port=port, lifespan="off",
                            log_level="warning")  # fmt: skip
    server = uvicorn.Server(config)
    task = asyncio.create_task(server.serve(sockets=[sock]))
    for _ in range(500):
        if server.started or task.done():
            break
        await asyncio.sleep(0.01)
    assert server.started, "uvicorn did not start"
    study, series = generate_uid(), generate_uid()
    files = [make_dicom(study=study, SeriesInstanceUID=series, InstanceNumber=n)
             for n in (1, 2)]  # fmt: skip
    datasets = [dcmread(io.BytesIO(f)) for f in files]

    def talk() -> dict[str, Any]:
        dw = DICOMwebClient(f"http://127.0.0.1:{port}", headers=w.h("doc1"))
        stored = dw.store_instances(datasets)
        found = dw.search_for_studies(search_filters={"PatientID": "MRN-p1"})
        none = dw.search_for_studies(search_filters={"PatientID": "MRN-p2"})
        in_series = dw.search_for_instances(study, series)
        got = dw.retrieve_instance(study, series, str(datasets[1].SOPInstanceUID))
        meta = dw.retrieve_instance_metadata(study, series, str(datasets[0].SOPInstanceUID))
        whole = list(dw.retrieve_series(study, series))
        frames = dw.retrieve_instance_frames(study, series, str(datasets[1].SOPInstanceUID),
                                             frame_numbers=[1])  # fmt: skip
        raw = dw._session.get(
            f"http://127.0.0.1:{port}/studies/{study}/series/{series}/instances/"
            f"{datasets[0].SOPInstanceUID}",
            headers={"Accept": 'multipart/related; type="application/dicom"'},
        )
        return {"stored": stored, "found": found, "none": none, "in_series": in_series,
                "got": got, "meta": meta, "whole": whole, "raw": raw,
                "frames": frames}  # fmt: skip

    try:
        out = await asyncio.to_thread(talk)
    finally:
        server.should_exit = True
        await asyncio.wait_for(task, 20)
        sock.close()
    stored = out["stored"]
    assert len(stored.ReferencedSOPSequence) == 2 and "FailedSOPSequence" not in stored
    assert [str(f.StudyInstanceUID) for f in map(Dataset.from_json, out["found"])] == [study]
    assert out["none"] == []
    assert sorted(int(i["00200013"]["Value"][0]) for i in out["in_series"]) == [1, 2]
    got = out["got"]
    assert got.SOPInstanceUID == datasets[1].SOPInstanceUID
    assert got.PixelData == datasets[1].PixelData and got.PatientID == "MRN-p1"
    assert Dataset.from_json(out["meta"]).SOPInstanceUID == datasets[0].SOPInstanceUID
    assert sorted(int(d.InstanceNumber) for d in out["whole"]) == [1, 2]
    assert out["frames"] == [datasets[1].PixelData]
    raw = out["raw"]  # what the client stored comes back byte for byte
    assert raw.status_code == 200
    part = raw.content.split(b"\r\n\r\n", 1)[1]
    served = part[: part.rindex(b"\r\n--")]
    assert dcmread(io.BytesIO(served)).SOPInstanceUID == datasets[0].SOPInstanceUID


async def test_a_damaged_file_is_never_served(web: Web) -> None:
    w = web
    data = make_dicom()
    answer = await _stow(w, "doc1", data)
    ds = dcmread(io.BytesIO(data))
    store = w.ctx.store
    assert isinstance(store, LocalVolume)
    (path,) = [p for p in (store.objects / "radiology").rglob("*") if p.is_file()]
    damaged = bytearray(path.read_bytes())
    damaged[len(damaged) // 2] ^= 1
    path.write_bytes(bytes(damaged))
    url = answer["00081199"]["Value"][0]["00081190"]["Value"][0]
    assert url.endswith(f"/radiology/{ds.SOPInstanceUID}")  # STOW's answer: the patient route
    base = f"/studies/{ds.StudyInstanceUID}/series/{ds.SeriesInstanceUID}"
    for path_ in (f"{base}/instances/{ds.SOPInstanceUID}", base, f"{base}/metadata"):
        r = await w.http.get(path_, headers=w.h("doc1"))
        assert r.status_code == 500 and r.headers["content-type"] == PROBLEM, path_
        assert r.json()["type"] == "urn:telemed:problem:integrity"
        assert b"DICM" not in r.content


def _octets(response: httpx.Response) -> list[bytes]:
    ctype = response.headers["content-type"]
    assert ctype.startswith('multipart/related; type="application/octet-stream"'), ctype
    head = f"Content-Type: {ctype}\r\nMIME-Version: 1.0\r\n\r\n".encode()
    message = email.parser.BytesParser(policy=email.policy.HTTP).parsebytes(head + response.content)
    assert message.is_multipart() and not message.defects, message.defects
    out = []
    for part in message.iter_parts():
        assert part.get_content_type() == "application/octet-stream"
        payload = part.get_payload(decode=True)
        assert isinstance(payload, bytes)
        out.append(payload)
    return out


async def test_frames_of_native_pixel_data(web: Web) -> None:
    w = web
    frames = [bytes([k]) * (12 * 16 * 2) for k in (7, 8, 9)]  # 16-bit, 12 x 16, three frames
    data = make_dicom(NumberOfFrames=3, PixelData=b"".join(frames))
    await _stow(w, "doc1", data)
    ds = dcmread(io.BytesIO(data))
    url = (f"/studies/{ds.StudyInstanceUID}/series/{ds.SeriesInstanceUID}/instances/"
           f"{ds.SOPInstanceUID}/frames")  # fmt: skip
    r = await w.http.get(f"{url}/2", headers=w.h("doc1"))
    assert r.status_code == 200, r.text
    assert _octets(r) == [frames[1]]
    r = await w.http.get(f"{url}/3,1", headers=w.h("nurse1", Accept=(
        'multipart/related; type="application/octet-stream"; transfer-syntax=1.2.840.10008.1.2.1'
    )))  # fmt: skip
    assert _octets(r) == [frames[2], frames[0]]
    for path, status in ((f"{url}/4", 404), (f"{url}/1,4", 404), (f"{url}/0", 422),
                         (f"{url}/x", 422), (f"{url}/1,", 422)):  # fmt: skip
        r = await w.http.get(path, headers=w.h("doc1"))
        assert r.status_code == status and r.headers["content-type"] == PROBLEM, path
    for accept in ('multipart/related; type="application/dicom"', "image/jpeg",
                   'multipart/related; type="application/octet-stream"; '
                   "transfer-syntax=1.2.840.10008.1.2.4.50"):  # fmt: skip
        r = await w.http.get(f"{url}/1", headers=w.h("doc1", Accept=accept))
        assert r.status_code == 406 and r.headers["content-type"] == PROBLEM, accept
    r = await w.http.get(f"{url}/1", headers=w.h("doc2"))
    assert r.status_code == 403 and r.headers["content-type"] == PROBLEM
