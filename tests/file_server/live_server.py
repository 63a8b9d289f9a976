"""A file server on a loopback socket (in-process uvicorn) with a visit in progress, for the
live relay's WebSocket tests, and composite units to feed its relay as the ingest would."""

from __future__ import annotations

import asyncio
import socket
import time
import uuid
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi import FastAPI
from numpy.typing import NDArray

from admin.config import AdminSettings
from file_server.app import create_app
from file_server.config import FileServerSettings
from file_server.context import ServerContext
from file_server.recorder import Unit, utc
from file_server.relay import Relay
from shared.codec.composite import CompositeEncoder
from shared.db import Encounter, EncounterStatus
from shared.security.keys import Keyring
from tests.admin.world import World, build_world

W, H = 96, 64
Planes = list[NDArray[np.uint8]]


@dataclass(frozen=True)
class Coded:
    """Pictures and their composite units (x264 layer, no B pictures)."""

    pictures: list[Planes]
    units: list[bytes]
    keys: list[bool]


def code_pictures(n: int, gop: int = 10, seed: int = 3) -> Coded:
    """``n`` moving test pictures (W x H, textured: a gradient, a moving bright square and
    noise), coded with a key unit every ``gop`` and an exact ROI on the key units."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:H, 0:W]
    mask = ((yy - H / 2) ** 2 / (H / 4) ** 2 + (xx - W / 2) ** 2 / (W / 5) ** 2) <= 1.0
    enc = CompositeEncoder(W, H, codec="x264", qp=30, gop=gop, bframes=0)
    pictures, units = [], []
    for k in range(n):
        y = ((xx * 2 + yy * 3 + 5 * k) % 200 + 20).astype(np.uint8)
        x0 = (4 * k) % (W - 16)
        y[8:24, x0 : x0 + 16] = 235
        y = np.clip(y.astype(np.int16) + rng.integers(-4, 5, y.shape), 0, 255).astype(np.uint8)
        u = np.full((H // 2, W // 2), 100 + (k % 40), np.uint8)
        v = np.full((H // 2, W // 2), 150, np.uint8)
        planes = [y, u, v]
        pictures.append(planes)
        units += enc.encode(planes, mask if k % gop == 0 else None)
    units += enc.flush()
    assert [u.frame for u in units] == list(range(n))
    return Coded(pictures, [u.data for u in units], [u.key for u in units])


def listening_socket() -> socket.socket:
    """A TCP socket bound to a port of the system's choosing on 127.0.0.1, for uvicorn to
    serve on (held from the start: no other process can take the port meanwhile)."""
    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind(("127.0.0.1", 0))
    sock.listen(128)
    return sock


@dataclass
class LiveServer:
    """The running file server, its world, and the visit in progress (``world["v1"]``)."""

    app: FastAPI
    ctx: ServerContext
    world: World
    admin: httpx.AsyncClient
    port: int

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def visit_id(self) -> uuid.UUID:
        return uuid.UUID(self.world["v1"])

    @property
    def relay(self) -> Relay:
        assert self.ctx.ingest.relay is not None
        return self.ctx.ingest.relay

    def ws_url(self, stream: str = "camera-1", visit: str | None = None) -> str:
        return f"ws://127.0.0.1:{self.port}/visits/{visit or self.world['v1']}/live/{stream}"

    def token(self, who: str) -> str:
        return self.world.headers[who]["Authorization"].removeprefix("Bearer ")

    def offer(self, index: int, data: bytes, key: bool, stream: str = "camera-1") -> None:
        """Hand one unit to the relay as the ingest does after buffering it."""
        unit = Unit(index, data, key, utc(time.time()), index * 6000, True)
        self.relay.offer(self.visit_id, stream, unit)


@pytest.fixture
async def live_server(
    client: httpx.AsyncClient,
    settings: AdminSettings,
    keys: Keyring,
    db_url: str,
    tmp_path: Path,
) -> AsyncIterator[LiveServer]:
    """The admin app (in-process), a file server serving HTTP on loopback, visit v1 of p1
    (doc1's) in progress; access rechecked every 0.3 s, viewers' queues of 6 units."""
    world = await build_world(client, settings)
    fs_settings = FileServerSettings(
        workdir=settings.workdir,
        database_url=db_url,
        tls=False,
        storage_url=str(tmp_path / "storage"),
        admin_url="http://admin.test",
        live_recheck_s=0.3,
        live_queue_units=6,
        live_key_interval_s=0.2,
    )
    app = create_app(fs_settings, keys)
    async with app.router.lifespan_context(app):
        ctx: ServerContext = app.state.ctx
        async with ctx.sessions() as db:
            visit = await db.get(Encounter, uuid.UUID(world["v1"]))
            assert visit is not None
            visit.status = EncounterStatus.in_progress
            await db.commit()
        sock = listening_socket()
        port = int(sock.getsockname()[1])
        config = uvicorn.Config(app, host="127.0.0.1", port=port, lifespan="off",
                                log_level="warning", ws_max_size=1 << 20)  # fmt: skip
        server = uvicorn.Server(config)
        task = asyncio.create_task(server.serve(sockets=[sock]))
        for _ in range(500):
            if server.started or task.done():
                break
            await asyncio.sleep(0.01)
        assert server.started, "uvicorn did not start"
        try:
            yield LiveServer(app, ctx, world, client, port)
        finally:
            server.should_exit = True
            await asyncio.wait_for(task, 20)
            sock.close()
