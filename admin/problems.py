"""RFC 9457 problem details for every error the admin API answers.

Each error is ``application/problem+json`` with ``type``, ``title``, ``status``, ``detail`` and,
where useful, extra members: ``errors`` (validation: one entry per field, naming it),
``conflicting_appointment_id`` (booking conflicts), ``error`` (OAuth2 error code).
"""

from __future__ import annotations

import logging
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ConfigDict
from sqlalchemy.exc import DataError, DBAPIError, IntegrityError
from starlette.exceptions import HTTPException as StarletteHTTPException

from shared.errors import AuthenticationError, TelemedError

logger = logging.getLogger(__name__)

PROBLEM_MEDIA_TYPE = "application/problem+json"
TYPE_PREFIX = "urn:telemed:problem:"

_HTTP_SLUGS = {
    400: "bad-request",
    401: "unauthorized",
    403: "forbidden",
    404: "not-found",
    405: "method-not-allowed",
    406: "not-acceptable",
    409: "conflict",
    413: "payload-too-large",
    415: "unsupported-media-type",
    422: "validation",
    429: "too-many-requests",
}


class FieldError(BaseModel):
    field: str
    message: str
    type: str


class Problem(BaseModel):
    """The problem details object (RFC 9457 section 3)."""

    model_config = ConfigDict(extra="allow")

    type: str
    title: str
    status: int
    detail: str | None = None
    instance: str | None = None
    errors: list[FieldError] | None = None


def problem_response(
    status: int,
    title: str,
    detail: str | None,
    slug: str,
    request: Request | None = None,
    headers: dict[str, str] | None = None,
    **extra: Any,
) -> JSONResponse:
    body: dict[str, Any] = {
        "type": TYPE_PREFIX + slug,
        "title": title,
        "status": status,
        "detail": detail,
    }
    if request is not None:
        body["instance"] = request.url.path
    body.update({k: v for k, v in extra.items() if v is not None})
    return JSONResponse(body, status_code=status, media_type=PROBLEM_MEDIA_TYPE, headers=headers)


def _telemed_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, TelemedError)
    headers = {"WWW-Authenticate": "Bearer"} if isinstance(exc, AuthenticationError) else None
    extra = jsonable_encoder({k: v for k, v in exc.extra.items() if not k.startswith("_")})
    return problem_response(
        exc.status, exc.title, exc.detail, exc.slug, request, headers=headers, **extra
    )


def _allowed_methods(request: Request) -> str:
    """The methods the OpenAPI schema documents for the request's path (RFC 9110 Allow)."""
    for template, ops in request.app.openapi().get("paths", {}).items():
        pattern = "^" + re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(template)) + "$"
        if re.match(pattern, request.url.path):
            return ", ".join(sorted(m.upper() for m in ops))
    return ""


def _http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    slug = _HTTP_SLUGS.get(exc.status_code, "http-error")
    title = slug.replace("-", " ").capitalize()
    headers = dict(exc.headers) if exc.headers else {}
    if exc.status_code == 405:
        headers["Allow"] = _allowed_methods(request)
    return problem_response(
        exc.status_code, title, str(exc.detail), slug, request, headers=headers or None
    )


def _field_name(loc: tuple[Any, ...] | list[Any]) -> str:
    return ".".join(str(part) for part in loc)


def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError)
    errors = [
        {
            "field": _field_name(err.get("loc", ())),
            "message": err.get("msg", ""),
            "type": err.get("type", ""),
        }
        for err in exc.errors()
    ]
    fields = ", ".join(e["field"] for e in errors) or "request"
    return problem_response(
        422,
        "Validation failed",
        f"invalid input in: {fields}",
        "validation",
        request,
        errors=errors,
    )


def _database_refused(request: Request, exc: Exception) -> JSONResponse:
    """Defence in depth: a constraint the API's own validation missed is still no 500."""
    assert isinstance(exc, DBAPIError)
    logger.warning(
        "database refused %s %s: %s", request.method, request.url.path, type(exc.orig).__name__
    )
    if isinstance(exc, IntegrityError):
        return problem_response(
            409, "Conflict", "the change conflicts with stored records", "conflict", request
        )
    return problem_response(
        422,
        "Rule violated",
        "a value does not fit the records (too long or out of range)",
        "rule-violated",
        request,
    )


def _unexpected(request: Request, exc: Exception) -> JSONResponse:
    logger.error("unhandled error on %s %s", request.method, request.url.path, exc_info=exc)
    return problem_response(
        500, "Internal error", "the server failed; nothing was changed", "internal", request
    )


def install_problem_handlers(app: FastAPI) -> None:
    """Route every error through problem JSON."""
    app.add_exception_handler(TelemedError, _telemed_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(IntegrityError, _database_refused)
    app.add_exception_handler(DataError, _database_refused)
    app.add_exception_handler(Exception, _unexpected)


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries documenting problem JSON for ``statuses``."""
    return {
        status: {
            "description": _HTTP_SLUGS.get(status, "error").replace("-", " "),
            "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}},
        }
        for status in statuses
    }
