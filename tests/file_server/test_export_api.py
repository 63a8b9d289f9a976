"""``GET /visits/{id}/streams/{s}/export.mp4`` and ``telemed physician export``: the camera
stream as H.264 in (fragmented) MP4 that a player opens, every stored frame in it at its
time, close to the robot's reconstruction (the wound as captured, not the grey of the
lossy layer), streamed in chunks, audited, refused as every records route."""

from __future__ import annotations

import io
from collections.abc import AsyncIterator
from pathlib import Path
from typing import Any

import av
import httpx
import numpy as np
import pytest
from sqlalchemy import select

from file_server.storage.local import LocalVolume
from physician_client import cli
from physician_client.client import PhysicianClient, Unreachable, sign_in
from shared.codec.x264 import frame_to_planes
from shared.db import AuditEvent
from tests.conftest import TEST_PASSWORD
from tests.file_server.test_records_api import (
    FIRST_INDEX,
    N_FRAMES,
    STREAM,
    Coded,
    Server,
    coded,
    server,
)
from tests.physician_client.test_cli import VISIT, one_line_error, physician
from tests.physician_client.test_viewer_app import Router

__all__ = ["coded", "server"]  # the stored visit's fixtures

SQLITE = pytest.mark.parametrize("backend", ["sqlite"])


def _psnr(a: np.ndarray[Any, Any], b: np.ndarray[Any, Any]) -> float:
    mse = float(np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2))
    return 99.0 if mse == 0 else 10 * np.log10(255.0**2 / mse)


def _frames(data: bytes) -> tuple[Any, list[tuple[float, list[np.ndarray[Any, Any]]]]]:
    with av.open(io.BytesIO(data), "r") as container:
        video = container.streams.video[0]
        info = (video.codec_context.name, video.codec_context.profile, video.width,
                video.height, container.format.name)  # fmt: skip
        got = [(float(f.time), frame_to_planes(f)) for f in container.decode(video=0)]
    return info, got


@SQLITE
async def test_export_plays_and_holds_every_frame(server: Server, coded: Coded) -> None:
    s, v1 = server, server.world["v1"]
    url = f"/visits/{v1}/streams/{STREAM}/export.mp4"
    chunks = []
    async with s.http.stream("GET", url, headers=s.h("doc1")) as r:
        assert r.status_code == 200
        assert r.headers["content-type"] == "video/mp4"
        assert r.headers["content-disposition"].startswith("attachment; filename=")
        async for chunk in r.aiter_bytes():
            chunks.append(chunk)
    data = b"".join(chunks)
    assert data[4:8] == b"ftyp" and b"moof" in data  # fragmented MP4, header first
    (codec, profile, w, h, fmt), frames = _frames(data)
    assert codec == "h264" and profile == "High" and (w, h) == (64, 48) and "mp4" in fmt
    assert len(frames) == N_FRAMES
    start = frames[0][0]  # (B pictures: the first may be presented a little after 0)
    assert [round((t - start) * 30) for t, _ in frames] == list(range(N_FRAMES))  # in time
    for (_, planes), want in zip(frames, coded.decoded, strict=True):
        assert _psnr(planes[0], want[0]) > 34  # the decoded stream (CRF 18 of noise)
    # the wound is there: inside the ROI close to what the robot captured
    assert _psnr(frames[0][1][0][coded.mask], coded.pictures[0][0][coded.mask]) > 34
    assert np.abs(frames[0][1][0][coded.mask].astype(int) - 128).mean() > 20  # not grey
    async with s.ctx.sessions() as db:
        rows = (await db.scalars(select(AuditEvent).where(AuditEvent.entity_type == "Media"))).all()
    (entry,) = [e for e in rows if (e.detail or {}).get("view") == "export"]
    assert str(entry.patient_id) == s.world["p1"]
    assert entry.detail == {"view": "export", "format": "mp4", "stream": STREAM,
                            "units": N_FRAMES, "first": FIRST_INDEX,
                            "last": FIRST_INDEX + N_FRAMES - 1}  # fmt: skip
    part = await s.http.get(url, params={"from": FIRST_INDEX + 1}, headers=s.h("doc1"))
    assert part.status_code == 409  # no key unit from there on: nothing decodes


@SQLITE
async def test_export_refusals(server: Server) -> None:
    s, v1 = server, server.world["v1"]
    url = f"/visits/{v1}/streams/{STREAM}/export.mp4"
    assert (await s.http.get(url)).status_code == 401
    for who, status in (("doc2", 404), ("nurse2", 404), ("admin", 403), ("robot1", 403)):
        r = await s.http.get(url, headers=s.h(who))
        assert r.status_code == status, (who, r.text)
    r = await s.http.get(f"/visits/{v1}/streams/audio/export.mp4", headers=s.h("doc1"))
    assert r.status_code == 422
    r = await s.http.get(f"/visits/{v1}/streams/camera-1/export.mp4", headers=s.h("doc1"))
    assert r.status_code == 409  # no such stream stored: nothing to export
    store = s.ctx.store
    assert isinstance(store, LocalVolume)
    path = store.objects / s.objects[1]
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0x01
    path.write_bytes(bytes(data))
    with pytest.raises(Exception, match="integrity|authenticat|damaged"):  # broken off
        async with s.http.stream("GET", url, headers=s.h("doc1")) as resp:
            async for _ in resp.aiter_bytes():
                pass


@SQLITE
async def test_client_export(client: httpx.AsyncClient, server: Server) -> None:
    router = Router(client._transport, server.http._transport)
    session = await sign_in("http://files.test", "doc1", TEST_PASSWORD, hospital="north",
                            transport=router)  # fmt: skip
    async with PhysicianClient(session, transport=router) as doctor:
        data = b"".join([c async for c in doctor.export_mp4(server.world["v1"], STREAM)])
    assert len(_frames(data)[1]) == N_FRAMES


class _FakeClient:
    def __init__(self, chunks: list[bytes], fail: bool = False) -> None:
        self.chunks, self.fail = chunks, fail

    async def export_mp4(self, visit: str, stream: str) -> AsyncIterator[bytes]:
        assert stream == "camera-2"
        for chunk in self.chunks:
            yield chunk
        if self.fail:
            raise Unreachable("the answer broke off")


def test_cli_writes_the_file_whole(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import asyncio

    def fake(chunks: list[bytes], fail: bool = False) -> None:
        def signed_in(_hospital: Any, action: Any) -> Any:
            return asyncio.run(action(_FakeClient(chunks, fail)))

        monkeypatch.setattr(cli, "_signed_in", signed_in)

    out = tmp_path / "visit.mp4"
    fake([b"ftyp", b"moov", b"moof"])
    cli.export(VISIT, out, "2", None)
    assert out.read_bytes() == b"ftypmoovmoof" and not list(tmp_path.glob("*.part"))
    assert '"bytes": 12' in capsys.readouterr().out
    fake([b"ftyp"], fail=True)
    with pytest.raises(Unreachable):
        cli.export(VISIT, tmp_path / "cut.mp4", "2", None)
    assert not (tmp_path / "cut.mp4").exists() and not list(tmp_path.glob("*.part"))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["export", VISIT, "out.mp4"], "--camera"),
        (["export", VISIT, "out.mp4", "--camera", "5"], "camera"),
        (["export", VISIT, "out.mkv", "--camera", "1"], "OUT must end in .mp4"),
        (["export", "v1", "out.mp4", "--camera", "1"], "VISIT_ID must be a visit id"),
        (["export", VISIT, "--camera", "1"], "OUT (an .mp4 file) is required"),
        (["export", VISIT, "out.mp4", "--camera", "1"], "not signed in"),
    ],
)
def test_cli_bad_input(tmp_path: Path, args: list[str], message: str) -> None:
    assert message in one_line_error(physician(tmp_path, *args))


def test_mp4_stream_of_many_frames_with_gaps() -> None:
    """Past the encoder's look-ahead (the muxer's header out, its time base in force), with
    indices that skip (a dropped frame keeps its gap in time) and a unit that does not decode."""
    from fractions import Fraction

    from shared.codec.composite import CompositeEncoder
    from shared.codec.mp4 import Mp4Stream

    enc = CompositeEncoder(64, 48, codec="x264", qp=30, gop=12, bframes=0)
    rng = np.random.default_rng(5)
    units = []
    for k in range(60):
        y = rng.integers(0, 256, (48, 64)).astype(np.uint8) // 4 + np.uint8(k * 3 % 128)
        chroma = np.full((24, 32), 128, np.uint8)
        units += [u.data for u in enc.encode([y, chroma, chroma.copy()])]
    mp4 = Mp4Stream(Fraction(30000, 1001), gop=12)
    indices = [i + (i // 10) for i in range(60)]  # a gap after every tenth
    chunks = []
    for index, unit in zip(indices, units, strict=True):
        assert mp4.add(index, unit)
        chunks.append(mp4.take())
    assert not mp4.add(999, b"not a unit") and mp4.skipped == 1
    chunks.append(mp4.close())
    assert sum(1 for c in chunks[:-1] if c) > 2  # written as it goes, not at the end
    _, frames = _frames(b"".join(chunks))
    assert len(frames) == 60
    start = frames[0][0]
    got = [round((t - start) * 30000 / 1001) for t, _ in frames]
    assert got == [i - indices[0] for i in indices]
