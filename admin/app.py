"""The admin web API application (FastAPI)."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.openapi.docs import get_swagger_ui_html, get_swagger_ui_oauth2_redirect_html
from fastapi.responses import FileResponse, HTMLResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from admin.api.deps import AppContext
from admin.api.routes import (
    appointments,
    audit,
    auth,
    health,
    oncall,
    patients,
    robots,
    users,
    visits,
)
from admin.config import AdminSettings
from admin.signin import AddressThrottle
from shared.api.authn import BearerAuthMiddleware
from shared.api.limits import BodyLimitMiddleware
from shared.api.problems import install_openapi, install_problem_handlers
from shared.db.audit import AuditWriter
from shared.db.engine import make_engine, make_sessionmaker
from shared.security.keys import Keyring
from shared.security.passwords import Passwords

logger = logging.getLogger(__name__)

API_VERSION = "1.0.0"

#: Swagger UI's files, vendored from the npm package swagger-ui-dist (see its README.md).
DOCS_ASSETS_DIR = Path(__file__).parent / "static" / "swagger-ui"
DOCS_ASSETS_PATH = "/docs/assets/"
_DOCS_ASSETS = {
    "swagger-ui-bundle.js": "text/javascript",
    "swagger-ui.css": "text/css",
    "favicon-32x32.png": "image/png",
}

#: Paths reachable without an access token: health, the token endpoints, the API docs.
PUBLIC_PATHS = frozenset(
    {"/health", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/auth/token", "/auth/refresh"}
    | {DOCS_ASSETS_PATH + name for name in _DOCS_ASSETS}
)


class HSTSMiddleware:
    """Add ``Strict-Transport-Security`` to every answer given over HTTPS.

    Parameters
    ----------
    app : ASGIApp
        The application.
    max_age_s : int
        The header's ``max-age``; 0 adds nothing.
    """

    def __init__(self, app: ASGIApp, max_age_s: int) -> None:
        self.app = app
        self.header = (b"strict-transport-security", f"max-age={max_age_s}".encode())
        self.enabled = max_age_s > 0

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if not self.enabled or scope["type"] != "http" or scope.get("scheme") != "https":
            await self.app(scope, receive, send)
            return

        async def send_with_hsts(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), self.header]}
            await send(message)

        await self.app(scope, receive, send_with_hsts)


def _add_docs(app: FastAPI) -> None:
    """``/docs``: Swagger UI with its scripts, style and icon from this service."""

    @app.get("/docs", include_in_schema=False)
    async def docs() -> HTMLResponse:
        return get_swagger_ui_html(
            openapi_url=app.openapi_url or "/openapi.json",
            title=f"{app.title} - API docs",
            swagger_js_url=DOCS_ASSETS_PATH + "swagger-ui-bundle.js",
            swagger_css_url=DOCS_ASSETS_PATH + "swagger-ui.css",
            swagger_favicon_url=DOCS_ASSETS_PATH + "favicon-32x32.png",
            oauth2_redirect_url="/docs/oauth2-redirect",
            swagger_ui_parameters={"validatorUrl": None},  # no badge from validator.swagger.io
        )

    @app.get("/docs/oauth2-redirect", include_in_schema=False)
    async def oauth2_redirect() -> HTMLResponse:
        return get_swagger_ui_oauth2_redirect_html()

    def asset(name: str, media_type: str) -> Callable[[], Awaitable[FileResponse]]:
        async def serve() -> FileResponse:
            return FileResponse(
                DOCS_ASSETS_DIR / name,
                media_type=media_type,
                headers={"Cache-Control": "public, max-age=86400"},
            )

        return serve

    for name, media_type in _DOCS_ASSETS.items():
        app.add_api_route(DOCS_ASSETS_PATH + name, asset(name, media_type), include_in_schema=False)


def create_app(settings: AdminSettings | None = None, keys: Keyring | None = None) -> FastAPI:
    """Build the service. The database engine opens in the lifespan, on the serving loop."""
    settings = settings or AdminSettings()
    keys = keys or Keyring.load(settings.keys_dir)
    passwords = Passwords(settings.password_policy)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        engine = make_engine(settings.resolved_database_url)
        sessions = make_sessionmaker(engine)
        writer = AuditWriter(sessions, keys.audit_key)
        app.state.ctx = AppContext(settings, keys, passwords, sessions, writer)
        logger.info("admin service up (database %s)", engine.dialect.name)
        try:
            yield
        finally:
            await writer.close()
            await engine.dispose()

    app = FastAPI(
        title="telemed admin",
        version=API_VERSION,
        summary="Users, robots, patients, care teams, robot schedules and visits.",
        lifespan=lifespan,
        docs_url=None,  # added below, with local assets, unless turned off
        redoc_url=None,
    )
    if settings.api_docs:
        if all((DOCS_ASSETS_DIR / name).is_file() for name in _DOCS_ASSETS):
            _add_docs(app)
        else:  # an install without the package data: no docs rather than broken ones
            logger.warning("API docs off: Swagger UI's files are missing from %s", DOCS_ASSETS_DIR)
    app.state.sign_in_throttle = AddressThrottle(
        settings.sign_in_max_failures, settings.sign_in_backoff_s, settings.sign_in_backoff_max_s
    )
    install_problem_handlers(app)
    for module in (health, auth, users, robots, patients, appointments, visits, audit, oncall):
        app.include_router(module.router)
    app.include_router(oncall.encounters)
    app.add_middleware(BearerAuthMiddleware, verify_key=keys.verify_key, public_paths=PUBLIC_PATHS)
    # Outermost: a body over the cap is refused before anything else, the door included.
    app.add_middleware(
        BodyLimitMiddleware,
        max_body_bytes=settings.max_body_bytes,
        body_timeout_s=settings.body_timeout_s,
    )
    app.add_middleware(HSTSMiddleware, max_age_s=settings.hsts_max_age_s)

    install_openapi(app, frozenset({"/health", "/auth/token", "/auth/refresh"}), "/auth/token")
    return app
