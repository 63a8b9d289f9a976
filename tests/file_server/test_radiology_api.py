"""A patient's radiology files through the file server, on both databases: ``POST
/patients/{id}/radiology`` stores a DICOM file bound to the patient by MRN (sealed in the
blob store, copied by backups), listed and retrieved byte for byte; malformed, truncated,
non-DICOM and other patients' files refused with a problem JSON and nothing stored (a few
hundred mutations of a valid file); only the patient's care team, every access audited
with the patient."""

from __future__ import annotations

import io
import uuid
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydicom import dcmread
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.uid import ExplicitVRLittleEndian, generate_uid
from sqlalchemy import func, select

from admin.config import AdminSettings
from file_server.api import radiology
from file_server.backup import take_backup
from file_server.config import FileServerSettings
from file_server.storage.local import LocalVolume
from file_server.storage.sealing import seal_object
from shared.db import AuditEvent, MediaSegment, RadiologyInstance
from tests.file_server.test_records_api import Server, coded, server

__all__ = ["coded", "server"]  # the stored visit's fixtures

#: The fuzzing runs on SQLite only (the checks are the parser's; both backends store alike).
SQLITE = pytest.mark.parametrize("backend", ["sqlite"])

CT_IMAGE = "1.2.840.10008.5.1.4.1.1.2"
PROBLEM = "application/problem+json"
REFUSALS = {
    "urn:telemed:problem:not-dicom",
    "urn:telemed:problem:dicom-invalid",
    "urn:telemed:problem:wrong-patient",
    "urn:telemed:problem:conflict",
}


def make_dicom(mrn: str = "MRN-p1", *, study: str | None = None, **attrs: Any) -> bytes:
    """A small CT image (16 x 12, 16-bit) as a DICOM Part-10 file, explicit VR LE."""
    ds = Dataset()
    ds.SpecificCharacterSet = "ISO_IR 100"
    ds.SOPClassUID = CT_IMAGE
    ds.SOPInstanceUID = generate_uid()
    ds.StudyDate = "20270215"
    ds.Modality = "CT"
    ds.StudyDescription = "CT chest"
    ds.PatientName = "Family-p1^Given-p1"
    ds.PatientID = mrn
    ds.PatientBirthDate = "19500517"
    ds.StudyInstanceUID = study or generate_uid()
    ds.SeriesInstanceUID = generate_uid()
    ds.SeriesNumber = 1
    ds.InstanceNumber = 1
    ds.Rows, ds.Columns = 12, 16
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit = 16, 12, 11
    ds.PixelRepresentation = 0
    ds.PixelData = (np.arange(12 * 16, dtype=np.uint16) * 17 % 4096).tobytes()
    with warnings.catch_warnings():  # invalid values on purpose
        warnings.simplefilter("ignore")
        for key, value in attrs.items():
            if value is None:
                delattr(ds, key)
            else:
                setattr(ds, key, value)
    ds.file_meta = FileMetaDataset()
    ds.file_meta.TransferSyntaxUID = ExplicitVRLittleEndian
    ds.file_meta.MediaStorageSOPClassUID = ds.SOPClassUID
    ds.file_meta.MediaStorageSOPInstanceUID = ds.SOPInstanceUID
    out = io.BytesIO()
    ds.save_as(out, enforce_file_format=True)
    return out.getvalue()


def _url(s: Server, patient: str = "p1") -> str:
    return f"/patients/{s.world[patient]}/radiology"


async def _stored(s: Server) -> tuple[int, list[Path]]:
    """Rows of ``radiology_instance`` and the objects under ``radiology/``."""
    async with s.ctx.sessions() as db:
        rows = int(await db.scalar(select(func.count()).select_from(RadiologyInstance)) or 0)
    store = s.ctx.store
    assert isinstance(store, LocalVolume)
    root = store.objects / "radiology"
    objects = sorted(p for p in root.rglob("*") if p.is_file()) if root.exists() else []
    return rows, objects


async def _post(s: Server, body: bytes, who: str = "doc1", patient: str = "p1") -> Any:
    headers = {**s.h(who), "Content-Type": "application/dicom"}
    return await s.http.post(_url(s, patient), headers=headers, content=body)


async def test_import_round_trip(server: Server) -> None:
    s = server
    study, series = generate_uid(), generate_uid()
    first = make_dicom(study=study, SeriesInstanceUID=series)
    second = make_dicom(study=study, SeriesInstanceUID=series, InstanceNumber=2)
    other = make_dicom(StudyDate="20260101")
    r = await _post(s, first)
    assert r.status_code == 201, r.text
    entry = r.json()
    assert entry["patient_id"] == s.world["p1"] and entry["study_uid"] == study
    assert entry["modality"] == "CT" and entry["size_bytes"] == len(first)
    assert (await _post(s, second, "nurse1")).status_code == 201
    assert (await _post(s, other)).status_code == 201
    again = await _post(s, first)
    assert again.status_code == 200 and again.json()["id"] == entry["id"]

    listing = await s.http.get(_url(s), headers=s.h("doc1"))
    assert listing.status_code == 200
    instances = listing.json()["instances"]
    assert [i["study_date"] for i in instances] == ["20260101", "20270215", "20270215"]
    assert [i["instance_number"] for i in instances[1:]] == [1, 2]
    by_study = await s.http.get(_url(s), params={"study": study}, headers=s.h("nurse1"))
    assert {i["study_uid"] for i in by_study.json()["instances"]} == {study}
    assert len(by_study.json()["instances"]) == 2

    got = await s.http.get(entry["url"], headers=s.h("doc1"))
    assert got.status_code == 200 and got.headers["content-type"] == "application/dicom"
    assert got.content == first
    assert dcmread(io.BytesIO(got.content)).PatientID == "MRN-p1"
    missing = await s.http.get(f"{_url(s)}/1.2.3.4", headers=s.h("doc1"))
    assert missing.status_code == 404 and missing.headers["content-type"] == PROBLEM

    rows, objects = await _stored(s)
    assert rows == 3 and len(objects) == 3
    for path in objects:  # sealed: no plaintext DICOM in the store
        data = path.read_bytes()
        assert b"DICM" not in data and b"MRN-p1" not in data


async def test_damaged_object_is_never_served(server: Server) -> None:
    s = server
    entry = (await _post(s, make_dicom())).json()
    _, (path,) = await _stored(s)
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 1
    path.write_bytes(bytes(data))
    r = await s.http.get(entry["url"], headers=s.h("doc1"))
    assert r.status_code == 500 and r.json()["type"] == "urn:telemed:problem:integrity"


async def test_refusals_store_nothing(server: Server, monkeypatch: pytest.MonkeyPatch) -> None:
    s = server
    valid = make_dicom()
    cases = [
        (b"", 415, "not-dicom"),
        (b"hello, not a DICOM file" * 10, 415, "not-dicom"),
        (b"\0" * 128 + b"DICM", 422, "dicom-invalid"),
        (valid[:200], 422, "dicom-invalid"),
        (valid[: len(valid) - 1], 422, "dicom-invalid"),
        (valid[: len(valid) - 100], 422, "dicom-invalid"),
        (make_dicom(PatientID=None), 422, "dicom-invalid"),
        (make_dicom(StudyInstanceUID="not-a-uid"), 422, "dicom-invalid"),
        (make_dicom(Rows=64), 422, "dicom-invalid"),
        (make_dicom("MRN-p2"), 422, "wrong-patient"),
        (make_dicom("mrn-p1"), 422, "wrong-patient"),
    ]
    for body, status, slug in cases:
        r = await _post(s, body)
        assert r.status_code == status, (slug, r.text)
        assert r.headers["content-type"] == PROBLEM
        assert r.json()["type"] == f"urn:telemed:problem:{slug}"
        assert "MRN-p2" not in r.text  # the file's values are never echoed
    monkeypatch.setattr(radiology, "MAX_IMPORT", len(valid) - 1)
    r = await _post(s, valid)
    assert r.status_code == 413 and r.json()["type"] == "urn:telemed:problem:too-large"
    assert await _stored(s) == (0, [])


def _mutate(rng: np.random.Generator, data: bytes) -> bytes:
    out = bytearray(data)
    kind = int(rng.integers(0, 6))
    at = int(rng.integers(0, len(out)))
    if kind == 0:  # flip bits
        for _ in range(int(rng.integers(1, 4))):
            out[int(rng.integers(0, len(out)))] ^= 1 << int(rng.integers(0, 8))
    elif kind == 1:  # truncate
        del out[at:]
    elif kind == 2:  # delete a run
        del out[at : at + int(rng.integers(1, 16))]
    elif kind == 3:  # insert random bytes
        out[at:at] = rng.integers(0, 256, int(rng.integers(1, 16)), dtype=np.uint8).tobytes()
    elif kind == 4:  # overwrite a length-like field with something huge
        out[at : at + 4] = rng.choice([b"\xff\xff\xff\xff", b"\xfe\xff\xff\x7f", b"\0\0\0\0"])
    else:  # random byte runs in the header region
        start = int(rng.integers(128, min(len(out), 600)))
        out[start : start + 8] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
    return bytes(out)


def _parses_as_p1(data: bytes) -> bool:
    try:
        return str(dcmread(io.BytesIO(data)).PatientID) == "MRN-p1"
    except Exception:
        return False


@SQLITE
async def test_mutated_files_are_refused_or_whole(server: Server) -> None:
    s = server
    rng = np.random.default_rng(15)
    accepted: dict[str, bytes] = {}
    refused = 0
    for n in range(300):
        body = _mutate(rng, make_dicom())
        r = await _post(s, body)
        assert r.status_code < 500, (n, r.status_code, r.text)
        if r.status_code in (200, 201):
            assert _parses_as_p1(body), n
            entry = r.json()
            back = await s.http.get(entry["url"], headers=s.h("doc1"))
            assert back.content == body
            accepted[entry["sop_uid"]] = body
        else:
            refused += 1
            assert 400 <= r.status_code < 500 and r.headers["content-type"] == PROBLEM, n
            assert r.json()["type"] in REFUSALS, (n, r.text)
    rows, objects = await _stored(s)
    assert rows == len(accepted) == len(objects)  # a refused file left nothing behind
    assert refused >= 100  # the mutations do hit the checks


async def test_care_team_only_and_audited(server: Server) -> None:
    s = server
    entry = (await _post(s, make_dicom())).json()
    body = make_dicom()
    for who, status in (("doc2", 403), ("nurse2", 403), ("admin", 403), ("robot1", 403)):
        for r in (
            await _post(s, body, who),
            await s.http.get(_url(s), headers=s.h(who)),
            await s.http.get(entry["url"], headers=s.h(who)),
        ):
            assert r.status_code == status, (who, r.request.url, r.text)
            assert r.headers["content-type"] == PROBLEM
    assert (await s.http.get(_url(s))).status_code == 401
    assert (await _stored(s))[0] == 1
    nobody = uuid.uuid4()  # not on any care team: 403 as for a patient of another's
    r = await s.http.get(f"/patients/{nobody}/radiology", headers=s.h("doc1"))
    assert r.status_code == 403
    async with s.ctx.sessions() as db:
        events = (
            await db.scalars(
                select(AuditEvent).where(AuditEvent.entity_type == "RadiologyInstance")
            )
        ).all()
    seen = {(str(e.actor_id), e.outcome, (e.detail or {}).get("view")) for e in events}
    assert (s.world["doc1"], "success", "radiology-import") in seen
    assert (s.world["doc2"], "denied", None) in seen
    assert (s.world["nurse2"], "denied", None) in seen
    assert {str(e.patient_id) for e in events} == {s.world["p1"], str(nobody)}

    reason = "emergency: treating physician unreachable"
    grant = await s.admin.post(
        f"/patients/{s.world['p1']}/break-glass", headers=s.h("doc2"), json={"reason": reason}
    )
    assert grant.status_code == 201, grant.text
    r = await s.http.get(entry["url"], headers=s.h("doc2"))
    assert r.status_code == 200
    async with s.ctx.sessions() as db:
        flagged = (
            await db.scalars(
                select(AuditEvent).where(
                    AuditEvent.entity_type == "RadiologyInstance",
                    AuditEvent.actor_id == uuid.UUID(s.world["doc2"]),
                    AuditEvent.break_glass.is_(True),
                )
            )
        ).all()
    assert [e.reason for e in flagged] == [reason]


async def test_backup_copies_radiology_objects(
    server: Server, db_url: str, settings: AdminSettings, tmp_path: Path
) -> None:
    s = server
    entry = (await _post(s, make_dicom())).json()
    async with s.ctx.sessions() as db:  # the fixture's sensor segment has no object: give it one
        segment = await db.scalar(select(MediaSegment).where(MediaSegment.stream == "sensors"))
        assert segment is not None
        sealed = seal_object(s.ctx.keys.kek, str(segment.id), str(segment.encounter_id), b"")
        await s.ctx.store.put(segment.storage_key, sealed)
    fs_settings = FileServerSettings(
        workdir=settings.workdir, database_url=db_url, tls=False,
        storage_url=str(tmp_path / "storage"),
    )  # fmt: skip
    summary = await take_backup(fs_settings, tmp_path / "backup", "a passphrase for the test")
    assert summary["missing"] == []
    async with s.ctx.sessions() as db:
        key = await db.scalar(
            select(RadiologyInstance.storage_key).where(
                RadiologyInstance.id == uuid.UUID(entry["id"])
            )
        )
    assert key is not None and (tmp_path / "backup" / "objects" / key).is_file()


def _related(*parts: bytes, boundary: str = "dicom-boundary-15") -> tuple[bytes, str]:
    body = b"".join(
        b"--" + boundary.encode() + b"\r\nContent-Type: application/dicom\r\n\r\n" + p + b"\r\n"
        for p in parts
    )
    body += b"--" + boundary.encode() + b"--\r\n"
    return body, f'multipart/related; type="application/dicom"; boundary={boundary}'


async def test_stow_rs_files_each_part_under_its_patient(server: Server) -> None:
    s = server
    mine, also_mine = make_dicom(), make_dicom()
    foreign, unknown, broken = make_dicom("MRN-p2"), make_dicom("MRN-nobody"), mine[:300]
    body, ctype = _related(mine, foreign, also_mine, unknown, broken)
    r = await s.http.post("/studies", headers={**s.h("doc1"), "Content-Type": ctype},
                          content=body)  # fmt: skip
    assert r.status_code == 202, r.text
    assert r.headers["content-type"] == "application/dicom+json"
    answer = r.json()
    stored = answer["00081199"]["Value"]
    assert [i["00081155"]["Value"][0] for i in stored] == [
        str(dcmread(io.BytesIO(f)).SOPInstanceUID) for f in (mine, also_mine)
    ]
    failed = answer["00081198"]["Value"]
    assert [i["00081197"]["Value"][0] for i in failed] == [0xC000] * 3
    got = await s.http.get(stored[0]["00081190"]["Value"][0], headers=s.h("doc1"))
    assert got.status_code == 200 and got.content == mine
    assert (await _stored(s))[0] == 2
    async with s.ctx.sessions() as db:  # the other physician's patient: a denial, audited
        denied = (
            await db.scalars(
                select(AuditEvent).where(
                    AuditEvent.entity_type == "RadiologyInstance", AuditEvent.outcome == "denied"
                )
            )
        ).all()
    assert [str(e.patient_id) for e in denied] == [s.world["p2"]]

    body, ctype = _related(mine)  # the same file again: stored already, nothing new
    r = await s.http.post("/studies", headers={**s.h("doc1"), "Content-Type": ctype},
                          content=body)  # fmt: skip
    assert r.status_code == 200 and "00081198" not in r.json()
    body, ctype = _related(foreign)
    r = await s.http.post("/studies", headers={**s.h("doc1"), "Content-Type": ctype},
                          content=body)  # fmt: skip
    assert r.status_code == 409 and r.json()["00081198"]["Value"][0]["00081197"]["Value"] == [
        0xC000
    ]
    for ctype in ("application/dicom", "multipart/related", "multipart/related; boundary=x"):
        r = await s.http.post("/studies", headers={**s.h("doc1"), "Content-Type": ctype},
                              content=mine)  # fmt: skip
        assert r.status_code == 415 and r.headers["content-type"] == PROBLEM, ctype
    assert (await _stored(s))[0] == 2
