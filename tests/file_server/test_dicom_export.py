"""``GET /visits/{id}/streams/{s}/frames/{k}.dcm``: a visit's frame as a DICOM VL
Photographic Image, read back by pydicom with the patient and study of the records and the
pixels of the frame endpoint's RGB, valid by ``dciodvfy`` (Debian's dicom3tools) with no
error, audited, refused as every records route; and importable into the patient's
radiology. On both databases."""

from __future__ import annotations

import asyncio
import io
import shutil
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from pydicom import dcmread
from pydicom.encaps import generate_fragments
from sqlalchemy import select

from file_server.dicom import MPEG4_HP41, VIDEO_PHOTOGRAPHIC, VL_PHOTOGRAPHIC, uid_from
from shared.codec.x264 import frame_to_planes
from shared.db import AuditEvent
from tests.file_server.test_export_api import _psnr
from tests.file_server.test_records_api import (
    FIRST_INDEX,
    N_FRAMES,
    STREAM,
    Server,
    _y4m,
    coded,
    server,
)

__all__ = ["coded", "server"]  # the stored visit's fixtures


def _url(s: Server, index: int, tail: str = ".dcm") -> str:
    return f"/visits/{s.world['v1']}/streams/{STREAM}/frames/{index}{tail}"


async def _dciodvfy(path: Path) -> list[str]:
    """``dciodvfy``'s output lines (it writes its findings to stderr)."""
    proc = await asyncio.create_subprocess_exec(
        "dciodvfy", str(path), stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT
    )
    out, _ = await proc.communicate()
    return out.decode(errors="replace").splitlines()


async def test_frames_export_as_vl_photographic(server: Server, tmp_path: Path) -> None:
    s = server
    v1 = s.world["v1"]
    for i in (0, 2, N_FRAMES - 1):
        index = FIRST_INDEX + i
        r = await s.http.get(_url(s, index), headers=s.h("doc1"))
        assert r.status_code == 200, r.text
        assert r.headers["content-type"] == "application/dicom"
        assert r.content[128:132] == b"DICM"
        ds = dcmread(io.BytesIO(r.content))
        assert ds.SOPClassUID == VL_PHOTOGRAPHIC
        assert ds.file_meta.MediaStorageSOPInstanceUID == ds.SOPInstanceUID
        assert str(ds.PatientName) == "Family-p1^Given-p1"
        assert ds.PatientID == "MRN-p1" and ds.PatientBirthDate == "19500517"
        assert ds.StudyInstanceUID == uid_from("study", v1)
        assert ds.SeriesInstanceUID == uid_from("series", v1, STREAM)
        assert ds.StudyDate == "20270301" and ds.StudyTime.startswith("090000")
        assert ds.SeriesNumber == 2 and ds.Modality == "XC"

        png = await s.http.get(_url(s, index, ""), headers=s.h("doc1"))
        bgr = cv2.imdecode(np.frombuffer(png.content, np.uint8), cv2.IMREAD_COLOR)
        assert bgr is not None
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        assert ds.Rows == rgb.shape[0] and ds.Columns == rgb.shape[1]
        assert np.array_equal(ds.pixel_array, rgb)
        captured = png.headers["x-captured-at"]  # 2027-03-01T09:00:00.066667Z
        date, time = captured[:10].replace("-", ""), captured[11:19].replace(":", "")
        assert ds.AcquisitionDateTime.startswith(date + time)
        assert ds.ContentDate == date and ds.ContentTime.startswith(time)

        path = tmp_path / f"frame-{index}.dcm"
        path.write_bytes(r.content)
        if shutil.which("dciodvfy") is None:
            pytest.skip("dciodvfy (Debian's dicom3tools) is not installed")
        lines = await _dciodvfy(path)
        assert "VLPhotographicImage" in [line.strip() for line in lines], lines
        errors = [line for line in lines if line.startswith("Error")]
        assert not errors, "\n".join(lines)

    again = await s.http.get(_url(s, FIRST_INDEX), headers=s.h("doc1"))
    first = await s.http.get(_url(s, FIRST_INDEX), headers=s.h("nurse1"))
    assert first.status_code == 200
    assert (
        dcmread(io.BytesIO(again.content)).SOPInstanceUID
        == dcmread(io.BytesIO(first.content)).SOPInstanceUID
    )  # the same frame is the same SOP instance

    async with s.ctx.sessions() as db:
        events = (
            await db.scalars(select(AuditEvent).where(AuditEvent.entity_type == "Media"))
        ).all()
    exports = [e for e in events if (e.detail or {}).get("format") == "dicom"]
    assert len(exports) == 5
    assert all(str(e.patient_id) == s.world["p1"] and e.entity_id == v1 for e in exports)


async def test_export_refused_as_every_records_route(server: Server) -> None:
    s = server
    for who, status in (("doc2", 404), ("nurse2", 404), ("admin", 403), ("robot1", 403)):
        r = await s.http.get(_url(s, FIRST_INDEX), headers=s.h(who))
        assert r.status_code == status, (who, r.text)
        assert r.headers["content-type"] == "application/problem+json"
    assert (await s.http.get(_url(s, FIRST_INDEX))).status_code == 401
    r = await s.http.get(_url(s, FIRST_INDEX + 99), headers=s.h("doc1"))
    assert r.status_code == 404
    r = await s.http.get(f"/visits/{s.world['v1']}/streams/audio/frames/1.dcm", headers=s.h("doc1"))
    assert r.status_code == 422


async def test_an_export_imports_into_the_patients_radiology(server: Server) -> None:
    s = server
    still = (await s.http.get(_url(s, FIRST_INDEX + 1), headers=s.h("doc1"))).content
    url = f"/patients/{s.world['p1']}/radiology"
    r = await s.http.post(url, headers={**s.h("doc1"), "Content-Type": "application/dicom"},
                          content=still)  # fmt: skip
    assert r.status_code == 201, r.text
    assert r.json()["sop_class_uid"] == VL_PHOTOGRAPHIC
    back = await s.http.get(r.json()["url"], headers=s.h("doc1"))
    assert back.content == still
    other = f"/patients/{s.world['p2']}/radiology"
    r = await s.http.post(other, headers={**s.h("doc2"), "Content-Type": "application/dicom"},
                          content=still)  # fmt: skip
    assert r.status_code == 422 and r.json()["type"] == "urn:telemed:problem:wrong-patient"


async def test_stream_exports_as_video_photographic(server: Server, tmp_path: Path) -> None:
    s = server
    v1 = s.world["v1"]
    r = await s.http.get(f"/visits/{v1}/streams/{STREAM}/export.dcm", headers=s.h("doc1"))
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/dicom"
    ds = dcmread(io.BytesIO(r.content))
    assert ds.SOPClassUID == VIDEO_PHOTOGRAPHIC and ds.file_meta.TransferSyntaxUID == MPEG4_HP41
    assert ds.PatientID == "MRN-p1" and str(ds.PatientName) == "Family-p1^Given-p1"
    assert ds.StudyInstanceUID == uid_from("study", v1)
    assert ds.NumberOfFrames == N_FRAMES and (ds.Rows, ds.Columns) == (48, 64)
    assert float(ds.FrameTime) == pytest.approx(1000 / 30, rel=1e-4)
    stream = b"".join(generate_fragments(ds.PixelData))
    with av.open(io.BytesIO(stream), "r", format="h264") as container:
        video = container.streams.video[0]
        assert video.codec_context.name == "h264" and video.codec_context.profile == "High"
        got = [frame_to_planes(f) for f in container.decode(video=0)]
    assert len(got) == N_FRAMES and got[0][0].shape == (48, 64)
    for i, planes in enumerate(got):  # close to the frame endpoint's decoded planes
        y4m = await s.http.get(
            f"/visits/{v1}/streams/{STREAM}/frames/{FIRST_INDEX + i}",
            headers={**s.h("doc1"), "Accept": "video/x-yuv4mpeg"},
        )
        _, want = _y4m(y4m.content)
        assert _psnr(planes[0], want[0]) > 35, i

    path = tmp_path / "video.dcm"
    path.write_bytes(r.content)
    if shutil.which("dciodvfy") is None:
        pytest.skip("dciodvfy (Debian's dicom3tools) is not installed")
    lines = await _dciodvfy(path)
    assert "VideoPhotographicImage" in [line.strip() for line in lines], lines
    assert not [line for line in lines if line.startswith("Error")], "\n".join(lines)
    async with s.ctx.sessions() as db:
        events = (
            await db.scalars(select(AuditEvent).where(AuditEvent.entity_type == "Media"))
        ).all()
    (entry,) = [e for e in events if (e.detail or {}).get("format") == "dicom-video"]
    assert str(entry.patient_id) == s.world["p1"] and (entry.detail or {})["units"] == N_FRAMES
