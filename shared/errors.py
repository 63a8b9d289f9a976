"""The project's error tree.

::

    TelemedError                 base; ``exit_code`` for the CLI, ``status`` for HTTP
    +-- ConfigurationError       bad settings, missing keys or workdir          (exit 2)
    +-- RecordError              a request the records cannot satisfy
    |   +-- NotFoundError        no such record                                 (HTTP 404)
    |   +-- ConflictError        unique key or booking overlap                  (HTTP 409)
    |   +-- RuleViolation        a domain rule, e.g. end before start           (HTTP 422)
    +-- AccessDenied             authenticated but not allowed                  (HTTP 403)
    +-- AuthenticationError      no or bad credentials                          (HTTP 401)
    +-- AuditChainError          the audit trail failed verification           (exit 3)
    +-- InputError (ValueError)  data a pure function refuses: an image, a rig, a frame

HTTP services render each as RFC 9457 problem JSON (``type``, ``title``, ``status``,
``detail``, plus the ``extra`` members).
"""

from __future__ import annotations

from typing import Any, ClassVar


class TelemedError(Exception):
    """Base of every error this project raises on purpose."""

    status: ClassVar[int] = 500
    exit_code: ClassVar[int] = 1
    title: ClassVar[str] = "Internal error"
    slug: ClassVar[str] = "internal"

    def __init__(self, detail: str, **extra: Any) -> None:
        super().__init__(detail)
        self.detail = detail
        self.extra = extra


class ConfigurationError(TelemedError):
    exit_code = 2
    title = "Configuration error"
    slug = "configuration"


class RecordError(TelemedError):
    status = 400
    title = "Bad request"
    slug = "bad-request"


class NotFoundError(RecordError):
    status = 404
    title = "Not found"
    slug = "not-found"


class ConflictError(RecordError):
    status = 409
    title = "Conflict"
    slug = "conflict"


class RuleViolation(RecordError):
    status = 422
    title = "Rule violated"
    slug = "rule-violated"


class AccessDenied(TelemedError):
    status = 403
    title = "Forbidden"
    slug = "forbidden"


class AuthenticationError(TelemedError):
    status = 401
    title = "Unauthorized"
    slug = "unauthorized"


class AuditChainError(TelemedError):
    exit_code = 3
    title = "Audit chain broken"
    slug = "audit-chain"


class InputError(TelemedError, ValueError):
    """Data that a computation refuses (the vision maths, codecs): the message says why."""

    status = 422
    title = "Unprocessable input"
    slug = "input"
