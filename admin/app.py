"""The admin web API application (FastAPI)."""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi

from admin.api.deps import AppContext
from admin.api.routes import appointments, audit, auth, health, patients, robots, users, visits
from admin.config import AdminSettings
from admin.signin import AddressThrottle
from shared.api.authn import BearerAuthMiddleware
from shared.api.limits import BodyLimitMiddleware
from shared.api.problems import Problem, install_problem_handlers
from shared.db.audit import AuditWriter
from shared.db.engine import make_engine, make_sessionmaker
from shared.security.keys import Keyring
from shared.security.passwords import Passwords

logger = logging.getLogger(__name__)

API_VERSION = "1.0.0"

#: Paths reachable without an access token: health, the token endpoints, the API docs.
PUBLIC_PATHS = frozenset(
    {"/health", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/auth/token", "/auth/refresh"}
)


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
        redoc_url=None,
    )
    app.state.sign_in_throttle = AddressThrottle(
        settings.sign_in_max_failures, settings.sign_in_backoff_s, settings.sign_in_backoff_max_s
    )
    install_problem_handlers(app)
    for module in (health, auth, users, robots, patients, appointments, visits, audit):
        app.include_router(module.router)
    app.add_middleware(BearerAuthMiddleware, verify_key=keys.verify_key, public_paths=PUBLIC_PATHS)
    # Outermost: a body over the cap is refused before anything else, the door included.
    app.add_middleware(
        BodyLimitMiddleware,
        max_body_bytes=settings.max_body_bytes,
        body_timeout_s=settings.body_timeout_s,
    )

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(
            title=app.title, version=app.version, summary=app.summary, routes=app.routes
        )
        components = schema.setdefault("components", {})
        components.setdefault("schemas", {})["Problem"] = Problem.model_json_schema(
            ref_template="#/components/schemas/{model}"
        )
        defs = components["schemas"]["Problem"].pop("$defs", {})
        components["schemas"].update(defs)
        components["securitySchemes"] = {
            "OAuth2": {
                "type": "oauth2",
                "flows": {"password": {"tokenUrl": "/auth/token", "scopes": {}}},
            }
        }
        public = {"/health", "/auth/token", "/auth/refresh"}
        for path, ops in schema.get("paths", {}).items():
            if path not in public:
                for op in ops.values():
                    op["security"] = [{"OAuth2": []}]
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app
