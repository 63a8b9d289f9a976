"""The physician client against the real services in-process (admin + file server over
ASGI): sign-in where the file server says, records, frames, token renewal, logout."""

from __future__ import annotations

import time

import httpx
import numpy as np
import pytest

from physician_client.client import ApiError, PhysicianClient, sign_in
from physician_client.session import NotSignedIn, Session
from tests.conftest import TEST_PASSWORD
from tests.file_server.test_records_api import FIRST_INDEX, STREAM, Coded, Server, _y4m

pytestmark = pytest.mark.parametrize("backend", ["sqlite"])  # the API tests cover both


class Hospital(httpx.AsyncBaseTransport):
    """Routes ``admin.test`` to the admin app and ``files.test`` to the file server."""

    def __init__(self, admin: httpx.AsyncBaseTransport, files: httpx.AsyncBaseTransport) -> None:
        self.routes = {"admin.test": admin, "files.test": files}
        self.seen: list[str] = []

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        self.seen.append(f"{request.method} {request.url.host}{request.url.path}")
        return await self.routes[request.url.host].handle_async_request(request)


@pytest.fixture
def hospital(client: httpx.AsyncClient, server: Server) -> Hospital:
    return Hospital(client._transport, server.http._transport)


async def test_sign_in_read_renew_logout(hospital: Hospital, server: Server, coded: Coded) -> None:
    with pytest.raises(ApiError, match="HTTP 400"):
        await sign_in("http://files.test", "doc1", "wrong-password", transport=hospital)
    session = await sign_in("http://files.test/", "doc1", TEST_PASSWORD, transport=hospital)
    assert session.admin_url == "http://admin.test" and session.hospital == "default"
    assert session.server_url == "http://files.test"
    assert "GET files.test/auth/config" in hospital.seen
    assert "POST admin.test/auth/token" in hospital.seen

    saved: list[Session] = []
    async with PhysicianClient(session, on_refresh=saved.append, transport=hospital) as c:
        show = await c.visit(server.world["v1"])
        assert show["streams"][0]["stream"] == STREAM and not saved
        got = await c.frame(server.world["v1"], STREAM, FIRST_INDEX + 1, "y4m")
        assert got.exact and got.media_type == "video/x-yuv4mpeg"
        planes = _y4m(got.data)[1]
        assert all(np.array_equal(a, b) for a, b in zip(planes, coded.decoded[1], strict=True))
        mask = await c.roi_mask(server.world["v1"], STREAM, FIRST_INDEX + 1)
        assert mask.startswith(b"\x89PNG")
        assert await c.unit(server.world["v1"], STREAM, FIRST_INDEX) == coded.units[0]

        # near expiry: renewed before the request
        first_refresh = session.refresh_token
        session.access_expires_at = time.time() + 5
        await c.manifest(server.world["v1"])
        assert len(saved) == 1 and session.refresh_token != first_refresh
        # a 401 (a token the server does not accept): renewed once, then retried
        session.access_token = "not-a-token"
        await c.manifest(server.world["v1"])
        assert len(saved) == 2 and session.access_token != "not-a-token"
        assert hospital.seen.count("POST admin.test/auth/refresh") == 2

        with pytest.raises(ApiError, match="HTTP 404"):
            await c.visit("1d0b1b8e-5a43-4c1e-9a53-1f7f3c1f0d2e")

        assert await c.logout() is True
        session.access_expires_at = 0  # the next request must renew, which now fails
        with pytest.raises(NotSignedIn, match="has ended"):
            await c.visit(server.world["v1"])


async def test_refused_roles(hospital: Hospital, server: Server) -> None:
    session = await sign_in("http://files.test", "admin", TEST_PASSWORD, transport=hospital)
    async with PhysicianClient(session, transport=hospital) as c:
        with pytest.raises(ApiError, match="HTTP 403") as err:
            await c.visit(server.world["v1"])
        assert err.value.http_status == 403
        assert err.value.problem_type == "urn:telemed:problem:forbidden"
