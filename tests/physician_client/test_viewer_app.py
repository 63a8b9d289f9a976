"""The viewer's local app in-process: its door (one-time token -> cookie, Host, origin), and
its API relaying the real admin service and file server (over ASGI) with the physician's
saved sign-ins, several hospitals with one of them down."""

from __future__ import annotations

import json
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from physician_client.client import sign_in
from physician_client.hospitals import Hospitals
from physician_client.live import LiveAnswer
from physician_client.session import Session, SessionStore
from physician_client.viewer.app import create_app
from physician_client.viewer.guard import COOKIE_NAME, LocalGuard
from physician_client.viewer.radiology import render_png
from tests.conftest import TEST_PASSWORD
from tests.file_server.test_radiology_api import make_dicom
from tests.file_server.test_records_api import FIRST_INDEX, STREAM, Server

pytestmark = pytest.mark.parametrize("backend", ["sqlite"])

PORT = 48123
ORIGIN = f"http://127.0.0.1:{PORT}"
TOKEN = "one-time-token-for-the-test"
CAMERA = int(STREAM.rsplit("-", 1)[1])


class Router(httpx.AsyncBaseTransport):
    """``admin.test`` -> the admin app, ``files.test`` -> the file server; any other host
    does not answer (a hospital that is down)."""

    def __init__(self, admin: httpx.AsyncBaseTransport, files: httpx.AsyncBaseTransport) -> None:
        self.routes = {"admin.test": admin, "files.test": files}

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        route = self.routes.get(request.url.host)
        if route is None:
            raise httpx.ConnectError("connection refused", request=request)
        return await route.handle_async_request(request)


class FakeBridge:
    """Stands in for :class:`physician_client.live.LiveBridge`."""

    def __init__(self) -> None:
        self.offers: list[tuple[str, int, str]] = []
        self.closed = False

    async def answer(self, visit_id: str, camera: int, sdp: str, type: str) -> tuple[str, str]:
        self.offers.append((visit_id, camera, type))
        return "v=0 answer", "answer"

    async def answer_visit(self, visit_id: str, sdp: str, type: str) -> LiveAnswer:
        self.offers.append((visit_id, 0, type))
        return LiveAnswer("v=0 answer", "answer", {"0": "camera-1", "1": "audio"})

    async def aclose(self) -> None:
        self.closed = True


@pytest.fixture
async def viewer(
    client: httpx.AsyncClient, server: Server, tmp_path: Path
) -> AsyncIterator[tuple[LocalGuard, FakeBridge, Hospitals]]:
    router = Router(client._transport, server.http._transport)
    store = SessionStore(tmp_path / "doc", use_keyring=False)
    store.save(await sign_in("http://files.test", "doc1", TEST_PASSWORD, hospital="north",
                             transport=router))  # fmt: skip
    down = Session("south", "http://down.test", "http://down-admin.test", "doc1", None,
                   "x", 1e12, "y", 1e12)  # fmt: skip
    store.save(down)
    hospitals = Hospitals(store, transport=router)
    bridge = FakeBridge()
    app = create_app(hospitals, port=PORT, token=TOKEN, live_factory=lambda c: bridge)
    yield app, bridge, hospitals
    await hospitals.aclose()


@asynccontextmanager
async def _browser(app: LocalGuard) -> AsyncIterator[httpx.AsyncClient]:
    """A client that has opened the one-time link (holds the cookie)."""
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url=ORIGIN) as http:
        r = await http.get(f"/?token={TOKEN}")
        assert r.status_code == 303 and r.headers["location"] == "/"
        cookie = r.headers["set-cookie"]
        assert "HttpOnly" in cookie and "SameSite=Strict" in cookie and TOKEN not in cookie
        yield http


async def test_the_door(viewer: tuple[LocalGuard, FakeBridge, Hospitals]) -> None:
    app = viewer[0]
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url=ORIGIN) as anon:
        r = await anon.get("/api/patients")
        assert r.status_code == 401
        assert r.headers["content-type"] == "application/problem+json"
        assert (await anon.get(f"/?token={TOKEN}x")).status_code == 403  # not the token
        rebound = await anon.get("/", headers={"Host": f"evil.example:{PORT}"})
        assert rebound.status_code == 421
        assert (await anon.get("/", headers={"Host": f"localhost:{PORT}"})).status_code == 421
    async with _browser(app) as http:
        page = await http.get("/")
        assert page.status_code == 200 and 'data-testid="current-view"' in page.text
        csp = page.headers["content-security-policy"]
        assert "script-src 'self'" in csp and "frame-ancestors 'none'" in csp
        assert page.headers["referrer-policy"] == "no-referrer"
        assert (await http.get("/static/viewer.js")).status_code == 200
        assert (await http.get("/static/../app.py")).status_code == 404
        # the token is spent: another browser (no cookie) gets nothing with it
    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url=ORIGIN) as late:
        assert (await late.get(f"/?token={TOKEN}")).status_code == 403
        forged = {"Cookie": f"{COOKIE_NAME}={TOKEN}"}  # the token is not the cookie's secret
        assert (await late.get("/", headers=forged)).status_code == 401
    assert app.token_spent


async def test_cross_origin_refused(
    viewer: tuple[LocalGuard, FakeBridge, Hospitals], server: Server
) -> None:
    async with _browser(viewer[0]) as http:
        v1 = server.world["v1"]
        body = {"body": "a note"}
        # a page on another local port is the same *site*: its POST carries the cookie
        r = await http.post(f"/api/visits/{v1}/comments", json=body,
                            headers={"Origin": "http://127.0.0.1:9999"})  # fmt: skip
        assert r.status_code == 403
        r = await http.post(f"/api/visits/{v1}/comments", json=body)  # no Origin at all
        assert r.status_code == 403
        r = await http.get("/api/patients", headers={"Sec-Fetch-Site": "same-site"})
        assert r.status_code == 403
        r = await http.get("/api/patients", headers={"Sec-Fetch-Site": "same-origin"})
        assert r.status_code == 200 and r.headers["cache-control"] == "no-store"


async def test_records_through_the_viewer(
    viewer: tuple[LocalGuard, FakeBridge, Hospitals], server: Server
) -> None:
    app, bridge, _ = viewer
    v1, p1 = server.world["v1"], server.world["p1"]
    post = {"headers": {"Origin": ORIGIN}}
    async with _browser(app) as http:
        listed = (await http.get("/api/patients")).json()
        assert [(p["identifier"], p["hospital"]) for p in listed["patients"]] == [
            ("MRN-p1", "north")
        ]
        assert [(e["hospital"], e["kind"]) for e in listed["errors"]] == [("south", "unreachable")]

        visits = (await http.get(f"/api/patients/{p1}/visits")).json()["visits"]
        assert v1 in [v["id"] for v in visits] and {v["hospital"] for v in visits} == {"north"}
        view = (await http.get(f"/api/visits/{v1}")).json()
        assert view["visit"]["id"] == v1 and view["hospital"] == "north"
        assert view["previous_visit"] == server.earlier["with_media"]
        areas = (await http.get(f"/api/patients/{p1}/areas")).json()
        assert [p["visit"] for p in areas["points"]] == [v1] and areas["fit"] is None
        # radiology: a CT image imported at the hospital, listed and drawn by the viewer
        ct = make_dicom()
        stored = await server.http.post(f"/patients/{p1}/radiology", content=ct, headers={
            **server.h("doc1"), "Content-Type": "application/dicom"})  # fmt: skip
        assert stored.status_code == 201, stored.text
        listed_ct = (await http.get(f"/api/patients/{p1}/radiology")).json()["instances"]
        assert [i["sop_uid"] for i in listed_ct] == [stored.json()["sop_uid"]]
        shown = await http.get(f"/api/patients/{p1}/radiology/{listed_ct[0]['sop_uid']}/image.png")
        assert shown.status_code == 200 and shown.headers["content-type"] == "image/png"
        assert shown.content == render_png(ct)
        bad = await http.get(f"/api/patients/{p1}/radiology/1.2.3/image.png")
        assert bad.status_code == 404 and bad.headers["content-type"] == "application/problem+json"
        progress = (await http.get(f"/api/patients/{p1}/progress")).json()  # the server's
        assert [e["visit"] for e in progress["series"]] == [v1] and progress["current"] is None
        assert progress["series"][0]["area_mm2"] == 412.0

        man = (await http.get(f"/api/visits/{v1}/manifest")).json()
        st = man["streams"][STREAM]
        assert st["index"][0] == FIRST_INDEX and st["t"][0] == 0.0 and st["key"][0] is True

        frame = await http.get(f"/api/visits/{v1}/frames/{CAMERA}/{FIRST_INDEX + 1}")
        assert frame.status_code == 200 and frame.headers["x-roi-exact"] == "true"
        img = cv2.imdecode(np.frombuffer(frame.content, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape[:2] == (48, 64) and float(img.std()) > 1.0
        mask = await http.get(f"/api/visits/{v1}/frames/{CAMERA}/{FIRST_INDEX}/roi.png")
        assert mask.status_code == 200 and mask.content.startswith(b"\x89PNG")
        assert (await http.get(f"/api/visits/{v1}/frames/5/0")).status_code == 422

        reg = await http.get(f"/api/visits/{v1}/registered/{CAMERA}/{FIRST_INDEX + 1}",
                             params={"previous": v1, "previous_index": FIRST_INDEX + 1,
                                     "roi_index": FIRST_INDEX,
                                     "previous_roi_index": FIRST_INDEX})  # fmt: skip
        assert reg.status_code == 200, reg.text
        alignment = json.loads(reg.headers["x-registration"])
        assert abs(alignment["dx"]) < 0.5 and abs(alignment["dy"]) < 0.5
        same = cv2.imdecode(np.frombuffer(reg.content, np.uint8), cv2.IMREAD_COLOR)
        assert np.abs(same.astype(int) - img.astype(int)).mean() < 2.0

        assert (await http.get(f"/api/visits/{v1}/comments")).json()["comments"] == []
        r = await http.post(f"/api/visits/{v1}/comments", json={"body": "healing well"}, **post)
        assert r.status_code == 201, r.text
        got = (await http.get(f"/api/visits/{v1}/comments")).json()["comments"]
        assert [c["body"] for c in got] == ["healing well"]

        r = await http.post(f"/api/visits/{v1}/requests", **post,
                            json={"what": "roi", "stream": STREAM,
                                  "polygon": [[1, 1], [30, 2], [20, 30]]})  # fmt: skip
        assert r.status_code == 409  # no robot connected: the file server's answer
        assert r.headers["content-type"] == "application/problem+json"
        assert "not connected" in r.json()["detail"]

        r = await http.post(f"/api/visits/{v1}/live/{CAMERA}/offer", **post,
                            json={"sdp": "v=0 offer", "type": "offer"})  # fmt: skip
        assert r.json() == {"sdp": "v=0 answer", "type": "answer"}
        assert bridge.offers == [(v1, CAMERA, "offer")]
        r = await http.post(f"/api/visits/{v1}/live/offer", **post,
                            json={"sdp": "v=0 offer", "type": "offer"})  # fmt: skip
        assert r.json() == {"sdp": "v=0 answer", "type": "answer",
                            "streams": {"0": "camera-1", "1": "audio"}}  # fmt: skip
        assert bridge.offers[-1] == (v1, 0, "offer")
        r = await http.post(f"/api/visits/{v1}/live/offer", **post,
                            json={"sdp": "v=0 offer", "type": "answer"})  # fmt: skip
        assert r.status_code == 422

        # the other hospital is down: named, it is a 502 problem, not a crash
        r = await http.get(f"/api/visits/{v1}", params={"hospital": "south"})
        assert r.status_code == 502 and r.json()["type"] == "urn:telemed:problem:unreachable"
        r = await http.get(f"/api/visits/{v1}", params={"hospital": "west"})
        assert r.status_code == 401 and "not signed in" in r.json()["detail"]


async def test_another_physician_sees_nothing(
    client: httpx.AsyncClient, server: Server, tmp_path: Path
) -> None:
    router = Router(client._transport, server.http._transport)
    store = SessionStore(tmp_path / "doc2", use_keyring=False)
    store.save(await sign_in("http://files.test", "doc2", TEST_PASSWORD, transport=router))
    async with Hospitals(store, transport=router) as hospitals:
        app = create_app(hospitals, port=PORT, token=TOKEN)
        async with _browser(app) as http:
            listed: dict[str, Any] = (await http.get("/api/patients")).json()
            assert server.world["p1"] not in [p["id"] for p in listed["patients"]]
            v1 = server.world["v1"]
            assert (await http.get(f"/api/visits/{v1}")).status_code == 404
            assert (
                await http.get(f"/api/visits/{v1}/frames/{CAMERA}/{FIRST_INDEX}")
            ).status_code == 404
            assert (await http.get(f"/api/patients/{server.world['p1']}/visits")).status_code in (
                403,
                404,
            )
