"""API docs without a CDN, HSTS, and TLS 1.2+ with AEAD suites only (issue 13).

``/docs`` loaded Swagger UI from a CDN without integrity checks; the assets are now served
by the service itself (or the docs turned off by a setting). HTTPS answers carry
``Strict-Transport-Security``; ``admin serve`` offers TLS 1.2 or later with AEAD cipher
suites only (no CBC).
"""

from __future__ import annotations

import asyncio
import re
import socket
import ssl
from collections.abc import AsyncIterator
from pathlib import Path

import httpx
import pytest
from fastapi import FastAPI

from admin.app import create_app
from admin.config import AdminSettings
from admin.launcher import admin_server
from admin.setup import initialise
from shared.security.keys import Keyring
from tests.conftest import TEST_PASSWORD


async def test_docs_load_nothing_from_elsewhere(client: httpx.AsyncClient) -> None:
    page = await client.get("/docs")
    assert page.status_code == 200
    urls = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", page.text)
    urls += re.findall(r"""(?:url|Url)\s*:\s*["']([^"']+)["']""", page.text)
    assert urls, page.text
    assert not [u for u in urls if "//" in u], urls  # every asset from this service
    assert '"validatorUrl": null' in page.text  # no badge fetched from the validator service
    for url in re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", page.text):
        asset = await client.get(url)  # anonymously, as a browser loads them
        assert asset.status_code == 200, url
        assert len(asset.content) > 100, url
    js = await client.get("/docs/assets/swagger-ui-bundle.js")
    assert js.headers["content-type"].startswith(("text/javascript", "application/javascript"))


@pytest.fixture
async def docs_off(settings: AdminSettings, keys: Keyring) -> AsyncIterator[httpx.AsyncClient]:
    app: FastAPI = create_app(settings.model_copy(update={"api_docs": False}), keys)
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://admin.test") as c:
            yield c


async def test_docs_can_be_turned_off(docs_off: httpx.AsyncClient) -> None:
    for path in ("/docs", "/docs/oauth2-redirect", "/docs/assets/swagger-ui-bundle.js"):
        assert (await docs_off.get(path)).status_code in (401, 404), path
    assert (await docs_off.get("/health")).status_code == 200


async def test_https_answers_carry_hsts(app: FastAPI) -> None:
    transport = httpx.ASGITransport(app=app)
    async with httpx.AsyncClient(transport=transport, base_url="https://admin.test") as c:
        for r in (await c.get("/health"), await c.get("/patients")):
            hsts = r.headers.get("strict-transport-security", "")
            assert re.fullmatch(r"max-age=\d{7,}", hsts), (r.status_code, hsts)
    async with httpx.AsyncClient(transport=transport, base_url="http://admin.test") as c:
        assert "strict-transport-security" not in (await c.get("/health")).headers


def _handshake(address: tuple[str, int], ca: Path, *, version: ssl.TLSVersion, ciphers: str) -> str:
    """The cipher suite negotiated with a client limited to ``version`` and ``ciphers``."""
    ctx = ssl.create_default_context(cafile=str(ca))
    ctx.minimum_version = ctx.maximum_version = version
    if version < ssl.TLSVersion.TLSv1_3:
        ctx.set_ciphers(ciphers)
    with (
        socket.create_connection(address, timeout=5) as raw,
        ctx.wrap_socket(raw, server_hostname=address[0]) as tls,
    ):
        cipher = tls.cipher()
        assert cipher is not None
        return cipher[0]


def test_served_tls_is_1_2_or_later_with_aead_suites_only(tmp_path: Path, db_url: str) -> None:
    workdir = tmp_path / "served"
    settings = AdminSettings(
        workdir=workdir,
        database_url=db_url,
        argon2_time_cost=1,
        argon2_memory_kib=64,
        argon2_parallelism=1,
    )
    asyncio.run(initialise(settings, "admin", TEST_PASSWORD))
    with admin_server(workdir, tls=True, env={"TELEMED_DATABASE_URL": db_url}) as server:
        assert server.ca_file is not None
        host, port = server.base_url.removeprefix("https://").split(":")
        address = (host, int(port))
        ca = ssl.create_default_context(cafile=str(server.ca_file))
        r = httpx.get(server.base_url + "/health", verify=ca)
        assert re.fullmatch(r"max-age=\d{7,}", r.headers.get("strict-transport-security", ""))
        # AEAD suites: TLS 1.3, and TLS 1.2 with GCM or ChaCha20-Poly1305.
        assert _handshake(address, server.ca_file, version=ssl.TLSVersion.TLSv1_3, ciphers="")
        for aead in ("ECDHE-ECDSA-AES128-GCM-SHA256", "ECDHE-ECDSA-CHACHA20-POLY1305"):
            assert _handshake(address, server.ca_file, version=ssl.TLSVersion.TLSv1_2, ciphers=aead)
        # CBC suites of TLS 1.2 are refused.
        for cbc in (
            "ECDHE-ECDSA-AES128-SHA256",
            "ECDHE-ECDSA-AES256-SHA384",
            "ECDHE-ECDSA-AES128-SHA",
        ):
            with pytest.raises(ssl.SSLError):
                _handshake(address, server.ca_file, version=ssl.TLSVersion.TLSv1_2, ciphers=cbc)
