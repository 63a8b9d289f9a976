"""RFC 9457 problem details for every error the HTTP services answer.

Each error is ``application/problem+json`` with ``type``, ``title``, ``status``, ``detail`` and,
where useful, extra members: ``errors`` (validation: one entry per field, naming it),
``conflicting_appointment_id`` (booking conflicts), ``error`` (OAuth2 error code). The
``type`` is ``urn:telemed:problem:<slug>``, the slug of the :class:`~shared.errors.TelemedError`
or of the HTTP status; a service installs the handlers with :func:`install_problem_handlers`.
An error's ``extra["_headers"]`` become response headers (``Retry-After`` of
:class:`TooManyRequests`); members starting with ``_`` never reach the body.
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

#: The media type of every error body.
PROBLEM_MEDIA_TYPE = "application/problem+json"
#: Every problem ``type`` URI starts with this.
TYPE_PREFIX = "urn:telemed:problem:"

_HTTP_SLUGS = {
    400: "bad-request",
    401: "unauthorized",
    403: "forbidden",
    404: "not-found",
    405: "method-not-allowed",
    406: "not-acceptable",
    408: "request-timeout",
    409: "conflict",
    413: "payload-too-large",
    415: "unsupported-media-type",
    422: "validation",
    429: "too-many-requests",
}


class FieldError(BaseModel):
    """One invalid input of a validation problem.

    Attributes
    ----------
    field : str
        Where the value was, dotted (``body.starts_at``, ``query.limit``).
    message : str
        What is wrong with it.
    type : str
        The validator's error type (``missing``, ``string_too_long`` ...).
    """

    field: str
    message: str
    type: str


class Problem(BaseModel):
    """The problem details object (RFC 9457 section 3); extra members are allowed."""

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
    """A problem JSON response.

    Parameters
    ----------
    status : int
        HTTP status code.
    title : str
        Short summary of the problem type.
    detail : str or None
        What went wrong with this request.
    slug : str
        Last part of the problem ``type`` URI (after :data:`TYPE_PREFIX`).
    request : Request, optional
        The request; its path becomes ``instance``.
    headers : dict of str to str, optional
        Extra response headers (``WWW-Authenticate``, ``Allow``).
    **extra : Any
        Extension members; those that are ``None`` are left out.

    Returns
    -------
    JSONResponse
        ``application/problem+json`` with ``status``.
    """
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


class TooManyRequests(TelemedError):
    """Too many attempts from this caller: answered 429 with ``Retry-After`` (seconds).

    Parameters
    ----------
    detail : str
        What is refused, and why.
    retry_after_s : int
        When to try again, whole seconds (at least 1).
    **extra : Any
        Extension members of the problem.
    """

    status = 429
    title = "Too many requests"
    slug = "too-many-requests"

    def __init__(self, detail: str, retry_after_s: int, **extra: Any) -> None:
        super().__init__(detail, _headers={"Retry-After": str(max(1, retry_after_s))}, **extra)


def _telemed_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, TelemedError)
    headers: dict[str, str] = dict(exc.extra.get("_headers") or {})
    if isinstance(exc, AuthenticationError):
        headers["WWW-Authenticate"] = "Bearer"
    extra = jsonable_encoder({k: v for k, v in exc.extra.items() if not k.startswith("_")})
    return problem_response(
        exc.status, exc.title, exc.detail, exc.slug, request, headers=headers or None, **extra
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
    """Route every error of ``app`` through problem JSON.

    Parameters
    ----------
    app : FastAPI
        The service; handlers are added for :class:`~shared.errors.TelemedError`, HTTP
        errors, request validation, database refusals and, last, any exception (500).
    """
    app.add_exception_handler(TelemedError, _telemed_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(IntegrityError, _database_refused)
    app.add_exception_handler(DataError, _database_refused)
    app.add_exception_handler(Exception, _unexpected)


def problem_responses(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` entries documenting problem JSON for ``statuses``.

    Parameters
    ----------
    *statuses : int
        HTTP status codes.

    Returns
    -------
    dict
        ``{status: {"description": ..., "content": {problem media type: Problem schema}}}``.
    """
    return {
        status: {
            "description": _HTTP_SLUGS.get(status, "error").replace("-", " "),
            "content": {PROBLEM_MEDIA_TYPE: {"schema": {"$ref": "#/components/schemas/Problem"}}},
        }
        for status in statuses
    }


def install_openapi(app: FastAPI, public: frozenset[str], token_url: str) -> None:
    """Give ``app`` an OpenAPI document that names what its routes promise: the
    :class:`Problem` schema their :func:`problem_responses` refer to, and OAuth2 (password
    flow at ``token_url``) on every path but those in ``public``. Built once, on first ask.
    """
    from fastapi.openapi.utils import get_openapi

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
                "flows": {"password": {"tokenUrl": token_url, "scopes": {}}},
            }
        }
        for path, ops in schema.get("paths", {}).items():
            if path not in public:
                for op in ops.values():
                    op["security"] = [{"OAuth2": []}]
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]
