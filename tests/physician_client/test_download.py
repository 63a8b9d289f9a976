"""``telemed physician download`` / ``open`` in-process against the real file server and
admin service (over ASGI): the visit sealed at rest, bound to the download; every kind of
damage refused naming the file; a wrong passphrase refused; the keyring path; the offline
viewer serving the download's frames equal to the server's, and nothing to the hospital."""

from __future__ import annotations

import hashlib
import json
import shutil
import uuid
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import select

from physician_client import download as dl
from physician_client.client import ApiError, PhysicianClient, sign_in
from physician_client.download import DownloadDamaged, DownloadRefused, KeySource
from physician_client.viewer.app import create_app
from physician_client.viewer.offline import OfflineHospitals
from shared.codec.frames import mask_png
from shared.db import AuditEvent
from shared.errors import InputError
from tests.conftest import TEST_PASSWORD
from tests.file_server.test_records_api import FIRST_INDEX, N_FRAMES, STREAM, Coded, Server
from tests.physician_client.test_viewer_app import ORIGIN, PORT, TOKEN, Router

pytestmark = pytest.mark.parametrize("backend", ["sqlite"])

PASSPHRASE = "a long download passphrase"
CAMERA = int(STREAM.rsplit("-", 1)[1])


@pytest.fixture(autouse=True)
def _cheap_scrypt(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(dl, "SCRYPT_N", 2**14)  # new downloads only; the header says which


class MemoryKeyring:
    """A keyring backend that keeps its secrets in a dict."""

    def __init__(self) -> None:
        self.items: dict[tuple[str, str], str] = {}

    def set_password(self, service: str, name: str, value: str) -> None:
        self.items[(service, name)] = value

    def get_password(self, service: str, name: str) -> str | None:
        return self.items.get((service, name))

    def delete_password(self, service: str, name: str) -> None:
        self.items.pop((service, name), None)


def _keys(passphrase: str = PASSPHRASE, keyring: Any = None) -> KeySource:
    return KeySource(keyring, lambda new: passphrase)


@asynccontextmanager
async def _doctor(
    client: httpx.AsyncClient, server: Server, user: str = "doc1"
) -> AsyncIterator[PhysicianClient]:
    router = Router(client._transport, server.http._transport)
    session = await sign_in("http://files.test", user, TEST_PASSWORD, hospital="north",
                            transport=router)  # fmt: skip
    async with PhysicianClient(session, transport=router) as doctor:
        yield doctor


async def _download(
    client: httpx.AsyncClient, server: Server, target: Path, keys: KeySource | None = None
) -> dict[str, Any]:
    async with _doctor(client, server) as doctor:
        await doctor.add_comment(server.world["v1"], "Granulating well")
        return await dl.download_visit(doctor, server.world["v1"], target, keys or _keys())


def _files(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file())


async def test_download_is_sealed_and_opens(
    client: httpx.AsyncClient, server: Server, coded: Coded, tmp_path: Path
) -> None:
    target = tmp_path / "copy"
    got = await _download(client, server, target)
    v1 = server.world["v1"]
    assert got["visit"] == v1 and got["key"] == "passphrase" and got["units"] == {STREAM: N_FRAMES}
    names = [p.relative_to(target).as_posix() for p in _files(target)]
    assert names == ["download.json", "manifest.tdl", f"media/{STREAM}/000000.tdl", "visit.tdl"]
    assert (target.stat().st_mode & 0o777) == 0o700
    assert all((p.stat().st_mode & 0o777) == 0o600 for p in _files(target))
    everything = b"".join(p.read_bytes() for p in _files(target))
    for unit in coded.units:  # nothing decrypted on disk: no unit, no name, no record
        assert unit[16:48] not in everything
    for plain in (b"MRN-p1", b"Granulating", b"heart-rate", b"laser-4cam"):
        assert plain not in everything
    header = json.loads((target / "download.json").read_text())
    assert header["visit"] == v1 and header["key"]["kdf"] == "scrypt"
    assert v1 in header["visit"] and "MRN" not in json.dumps(header)

    opened = dl.open_download(target, _keys())
    assert opened.info()["files"] == got["files"] == len(names) == 4
    assert got["bytes"] == sum(p.stat().st_size for p in _files(target))
    server_manifest = (await server.http.get(f"/visits/{v1}/manifest",
                                             headers=server.h("doc1"))).json()  # fmt: skip
    assert opened.server_manifest == server_manifest  # per-unit SHA-256 as the server's
    assert [c["body"] for c in opened.record["comments"]] == ["Granulating well"]
    assert opened.record["patient"]["identifier"] == "MRN-p1"
    for i in range(N_FRAMES):
        assert opened.unit(STREAM, FIRST_INDEX + i) == coded.units[i]
    # decoded here as the file server decodes: the same planes, the same mask
    for k in (FIRST_INDEX + 3, FIRST_INDEX + 1, FIRST_INDEX + 2, FIRST_INDEX + 4):
        planes, mask, _ = opened.frame(STREAM, k)
        for got_plane, want in zip(planes, coded.decoded[k - FIRST_INDEX], strict=True):
            assert (got_plane == want).all()
        r = await server.http.get(f"/visits/{v1}/streams/{STREAM}/frames/{k}/roi.png",
                                  headers=server.h("doc1"))  # fmt: skip
        assert mask_png(mask) == r.content

    # the server audited the download: one entry per stream, naming it
    async with server.ctx.sessions() as db:
        rows = (await db.scalars(select(AuditEvent).where(AuditEvent.entity_type == "Media"))).all()
    units = [e.detail for e in rows if (e.detail or {}).get("view") == "units"]
    assert units == [{"view": "units", "stream": STREAM, "units": N_FRAMES, "first": FIRST_INDEX,
                      "last": FIRST_INDEX + N_FRAMES - 1,
                      "download": got["download_id"]}]  # fmt: skip


async def test_wrong_passphrase_and_damage_refused(
    client: httpx.AsyncClient, server: Server, tmp_path: Path
) -> None:
    target = tmp_path / "copy"
    await _download(client, server, target)
    with pytest.raises(DownloadRefused, match="wrong passphrase"):
        dl.open_download(target, _keys("not the passphrase"))

    media = f"media/{STREAM}/000000.tdl"

    def damaged(change: Any) -> str:
        copy = tmp_path / f"d-{uuid.uuid4().hex[:8]}"
        shutil.copytree(target, copy)
        change(copy)
        with pytest.raises(DownloadDamaged) as info:
            dl.open_download(copy, _keys())
        assert info.value.exit_code == 3
        return str(info.value)

    def flip(rel: str, at: int = -20) -> Any:
        def go(root: Path) -> None:
            data = bytearray((root / rel).read_bytes())
            data[at] ^= 0x01
            (root / rel).write_bytes(bytes(data))

        return go

    for rel in (media, "manifest.tdl", "visit.tdl"):
        message = damaged(flip(rel))
        assert rel in message and "failed authentication" in message, message
    assert media in damaged(flip(media, 30))  # in the ciphertext's first bytes too
    assert media in damaged(lambda r: (r / media).unlink())  # missing
    assert "extra.bin" in damaged(lambda r: (r / "media" / "extra.bin").write_bytes(b"x"))
    assert media in damaged(lambda r: (r / media).write_bytes((r / media).read_bytes()[:-1]))

    def header(root: Path) -> None:
        h = json.loads((root / "download.json").read_text())
        h["hospital"] = "elsewhere"
        (root / "download.json").write_text(json.dumps(h))

    assert "download.json was altered" in damaged(header)

    # a file of another download of the same visit, put in its place, does not open
    other = tmp_path / "other"
    await _download(client, server, other)
    message = damaged(lambda r: shutil.copyfile(other / media, r / media))
    assert media in message and "failed authentication" in message


async def test_keyring_key(client: httpx.AsyncClient, server: Server, tmp_path: Path) -> None:
    backend = MemoryKeyring()
    target = tmp_path / "copy"
    got = await _download(client, server, target, _keys("", keyring=backend))
    assert got["key"] == "keyring"
    assert list(backend.items) == [(dl.KEYRING_SERVICE, got["download_id"])]
    assert "salt" not in (target / "download.json").read_text()
    opened = dl.open_download(target, _keys("", keyring=backend))
    assert opened.info()["key"] == "keyring"
    with pytest.raises(DownloadRefused, match="not in this computer's keyring"):
        dl.open_download(target, _keys(PASSPHRASE, keyring=MemoryKeyring()))
    # --use-passphrase: a passphrase even where a keyring answers
    portable = tmp_path / "portable"
    async with _doctor(client, server) as doctor:
        got = await dl.download_visit(doctor, server.world["v1"], portable,
                                      _keys(keyring=backend), use_passphrase=True)  # fmt: skip
    assert got["key"] == "passphrase" and len(backend.items) == 1
    dl.open_download(portable, _keys())


async def test_who_may_not_download(
    client: httpx.AsyncClient, server: Server, tmp_path: Path
) -> None:
    target = tmp_path / "copy"
    async with _doctor(client, server, "doc2") as other:
        with pytest.raises(ApiError) as info:
            await dl.download_visit(other, server.world["v1"], target, _keys())
    assert info.value.http_status == 404 and not target.exists()
    r = await server.http.get(f"/visits/{server.world['v1']}/streams/{STREAM}/units",
                              headers=server.h("doc2"))  # fmt: skip
    assert r.status_code == 404
    for who, status in (("admin", 403), ("robot1", 403)):
        r = await server.http.get(f"/visits/{server.world['v1']}/streams/{STREAM}/units",
                                  headers=server.h(who))  # fmt: skip
        assert r.status_code == status, who
    full = tmp_path / "full"
    full.mkdir()
    (full / "x").write_text("x")
    async with _doctor(client, server) as doctor:
        with pytest.raises(InputError, match="not empty"):
            await dl.download_visit(doctor, server.world["v1"], full, _keys())


async def test_units_stream_framing(server: Server, coded: Coded) -> None:
    v1 = server.world["v1"]
    r = await server.http.get(f"/visits/{v1}/streams/{STREAM}/units",
                              params={"from": FIRST_INDEX + 1, "to": FIRST_INDEX + 3},
                              headers=server.h("doc1"))  # fmt: skip
    assert r.status_code == 200 and r.headers["x-units"] == "3"
    assert int(r.headers["content-length"]) == len(r.content)
    from shared.protocol.upload import parse_units

    units = parse_units(r.content)
    assert [u[0] for u in units] == [FIRST_INDEX + 1, FIRST_INDEX + 2, FIRST_INDEX + 3]
    assert [u[1] for u in units] == coded.units[1:4]
    assert [u[2] for u in units] == coded.keys[1:4]


async def test_offline_viewer(client: httpx.AsyncClient, server: Server, tmp_path: Path) -> None:
    target = tmp_path / "copy"
    await _download(client, server, target)
    opened = dl.open_download(target, _keys())
    v1, p1 = server.world["v1"], server.world["p1"]
    hospitals = OfflineHospitals(opened)
    app = create_app(hospitals, port=PORT, token=TOKEN, first_hospital=opened.hospital,
                     offline=opened.info())  # fmt: skip
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url=ORIGIN) as http:
        assert (await http.get(f"/?token={TOKEN}")).status_code == 303
        session = (await http.get("/api/session")).json()
        assert session["offline"]["visit"] == v1 and session["hospitals"] == ["north"]
        listed = (await http.get("/api/patients")).json()
        assert [(p["id"], p["hospital"]) for p in listed["patients"]] == [(p1, "north")]
        visits = (await http.get(f"/api/patients/{p1}/visits")).json()["visits"]
        assert [v["id"] for v in visits] == [v1]
        view = (await http.get(f"/api/visits/{v1}")).json()
        assert view["previous_visit"] is None and view["distance"][0]["distance_mm"] == 301.5
        areas = (await http.get(f"/api/patients/{p1}/areas")).json()
        assert [p["visit"] for p in areas["points"]] == [v1]
        man = (await http.get(f"/api/visits/{v1}/manifest")).json()
        assert man["streams"][STREAM]["index"][0] == FIRST_INDEX
        for k in range(FIRST_INDEX, FIRST_INDEX + N_FRAMES):
            offline = await http.get(f"/api/visits/{v1}/frames/{CAMERA}/{k}")
            online = await server.http.get(f"/visits/{v1}/streams/{STREAM}/frames/{k}",
                                           headers=server.h("doc1"))  # fmt: skip
            assert offline.status_code == 200 and offline.content == online.content
            assert offline.headers["x-roi-exact"] == online.headers["x-roi-exact"]
            mask = await http.get(f"/api/visits/{v1}/frames/{CAMERA}/{k}/roi.png")
            online = await server.http.get(f"/visits/{v1}/streams/{STREAM}/frames/{k}/roi.png",
                                           headers=server.h("doc1"))  # fmt: skip
            assert mask.content == online.content
        comments = (await http.get(f"/api/visits/{v1}/comments")).json()["comments"]
        assert [c["body"] for c in comments] == ["Granulating well"]
        post = {"Origin": ORIGIN}
        r = await http.post(f"/api/visits/{v1}/comments", json={"body": "x"}, headers=post)
        assert r.status_code == 409 and r.json()["type"] == "urn:telemed:problem:offline"
        r = await http.post(f"/api/visits/{v1}/requests", json={"what": "sensors"}, headers=post)
        assert r.status_code == 409
        assert (await http.get(f"/api/visits/{uuid.uuid4()}")).status_code == 404
        assert (await http.get(f"/api/visits/{v1}/frames/{CAMERA}/99999")).status_code == 404
    await hospitals.aclose()
    digest = hashlib.sha256(opened.unit(STREAM, FIRST_INDEX)).hexdigest()
    assert digest == opened.server_manifest["streams"][0]["frames"][0]["sha256"]
