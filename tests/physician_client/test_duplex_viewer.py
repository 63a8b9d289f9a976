"""The viewer's side of the duplex in-process: the page carries the call's button and script,
and an offer for a visit whose file server cannot be reached for the call is answered with
problem JSON (409), not an error page."""

from __future__ import annotations

import uuid

import pytest

from physician_client.hospitals import Hospitals
from physician_client.viewer.guard import LocalGuard
from tests.physician_client.test_viewer_app import ORIGIN, FakeBridge, _browser, viewer

__all__ = ["viewer"]  # the fixture, shared with the viewer's own tests

pytestmark = pytest.mark.parametrize("backend", ["sqlite"])


async def test_the_page_offers_a_call(viewer: tuple[LocalGuard, FakeBridge, Hospitals]) -> None:
    async with _browser(viewer[0]) as http:
        page = (await http.get("/")).text
        assert 'data-testid="duplex"' in page and "/static/duplex.js" in page
        script = await http.get("/static/duplex.js")
        assert script.status_code == 200 and "getUserMedia" in script.text
        assert script.headers["content-type"].startswith("text/javascript")
        visit = str(uuid.uuid4())
        # files.test is reached over HTTP only (in-process): the call's WebSocket is not
        r = await http.post(f"/api/visits/{visit}/duplex/offer?hospital=north",
                            json={"sdp": "v=0\r\n", "type": "offer"},
                            headers={"Origin": ORIGIN})  # fmt: skip
        assert r.status_code == 409, r.text
        assert r.headers["content-type"] == "application/problem+json"
        assert r.json()["type"].endswith("duplex-unavailable")
        bad = await http.post(f"/api/visits/{visit}/duplex/offer?hospital=north",
                              json={"sdp": "v=0\r\n", "type": "answer"},
                              headers={"Origin": ORIGIN})  # fmt: skip
        assert bad.status_code == 422
        gone = await http.delete(f"/api/visits/{visit}/duplex?hospital=north",
                                 headers={"Origin": ORIGIN})  # fmt: skip
        assert gone.status_code == 204
