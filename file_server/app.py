"""The file server application (FastAPI): control channel, uploads, records API, health."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Request, Response

from file_server import duplex, metrics
from file_server.api import (
    compare,
    dicom_export,
    dicomweb,
    downloads,
    ehr,
    exports,
    live,
    progress,
    radiology,
    records,
    segments,
    stored,
    uploads,
)
from file_server.completion import Completion
from file_server.config import FileServerSettings
from file_server.context import ServerContext
from file_server.control import router as control_router
from file_server.ingest import Ingest
from file_server.recorder import Recorder
from file_server.relay import Relay
from file_server.storage import open_store
from shared.api.authn import BearerAuthMiddleware
from shared.api.problems import install_openapi, install_problem_handlers
from shared.db.audit import AuditWriter
from shared.db.engine import make_engine, make_sessionmaker
from shared.security.keys import Keyring

log = logging.getLogger(__name__)

PUBLIC_PATHS = frozenset({"/health", "/metrics", "/auth/config", "/openapi.json", "/docs"})


async def _noop(*_: Any) -> None:
    return None


def create_app(settings: FileServerSettings | None = None, keys: Keyring | None = None) -> FastAPI:
    """Build the service; the database, the store and the ingest open in the lifespan."""
    settings = settings or FileServerSettings()
    keys = keys or Keyring.load(settings.keys_dir)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        engine = make_engine(settings.resolved_database_url)
        sessions = make_sessionmaker(engine)
        writer = AuditWriter(sessions, keys.audit_key)
        store = open_store(settings.resolved_storage, reserve_bytes=settings.storage_reserve_bytes)
        recorder = Recorder(
            sessions, store, keys.kek, _noop, _noop,
            segment_frames=settings.segment_frames, segment_seconds=settings.segment_seconds,
            visit_quota_bytes=settings.visit_quota_bytes,
        )  # fmt: skip
        ingest = Ingest(settings, recorder)
        ingest.relay = relay = Relay(
            ingest.push, max_units=settings.live_queue_units, max_bytes=settings.live_queue_bytes,
            key_interval_s=settings.live_key_interval_s,
        )  # fmt: skip
        recorder.start()
        app.state.ctx = ServerContext(
            settings, keys, sessions, writer, store, ingest, settings.admin_url,
            Completion(sessions),
        )  # fmt: skip
        log.info("file server up (database %s)", engine.dialect.name)
        try:
            yield
        finally:
            await relay.aclose()
            await ingest.aclose()
            await recorder.aclose()
            await writer.close()
            await store.aclose()
            await engine.dispose()

    app = FastAPI(
        title="telemed file server",
        version="1.0.0",
        summary="Media ingest and storage, visits' media and measurements for physicians.",
        lifespan=lifespan,
        redoc_url=None,
    )
    install_problem_handlers(app)
    app.include_router(control_router)
    app.include_router(uploads.router)
    app.include_router(dicom_export.router)  # before records: frames/{k}.dcm
    app.include_router(records.router)
    app.include_router(downloads.router)
    app.include_router(compare.router)
    app.include_router(progress.router)
    app.include_router(segments.router)
    app.include_router(ehr.router)
    app.include_router(exports.router)
    app.include_router(radiology.router)
    app.include_router(dicomweb.router)
    app.include_router(live.router)
    app.include_router(duplex.router)  # the physician's camera and microphone to the robot
    app.include_router(stored.router)

    @app.get("/health", tags=["health"])
    async def health(request: Request) -> dict[str, Any]:
        """Liveness and the storage's free space (no PHI)."""
        ctx: ServerContext = request.app.state.ctx
        return {"status": "ok", "storage_free_bytes": await ctx.store.free_bytes(),
                "visits": len(ctx.ingest.visits)}  # fmt: skip

    @app.get("/auth/config", tags=["auth"])
    async def auth_config(request: Request) -> dict[str, Any]:
        """Where physicians sign in (the admin service)."""
        ctx: ServerContext = request.app.state.ctx
        return {"admin_url": ctx.admin_url}

    @app.get("/metrics", tags=["health"])
    async def prometheus(request: Request) -> Response:
        """Prometheus text: frames received, repaired, lost, stored; bytes; sessions; free."""
        ctx: ServerContext = request.app.state.ctx
        relay = ctx.ingest.relay.stats() if ctx.ingest.relay is not None else {}
        body = metrics.render({**ctx.ingest.stats(), **relay}, await ctx.store.free_bytes())
        return Response(body, media_type=metrics.CONTENT_TYPE)

    app.add_middleware(BearerAuthMiddleware, verify_key=keys.verify_key, public_paths=PUBLIC_PATHS)
    # the tokens come from the admin service (its /auth/token), as /auth/config says
    install_openapi(app, PUBLIC_PATHS, f"{(settings.admin_url or '').rstrip('/')}/auth/token")
    return app
