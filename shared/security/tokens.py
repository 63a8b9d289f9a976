"""Access tokens (EdDSA-signed JWTs, short-lived) and opaque refresh tokens.

Access token claims: ``iss``, ``aud``, ``sub`` (``user:<uuid>`` or ``robot:<uuid>``), ``role``,
``iat``, ``exp``, ``jti``. Refresh tokens are 256-bit random strings; only their SHA-256 is
stored, and each use rotates them (see :mod:`shared.db.access`).
"""

from __future__ import annotations

import hashlib
import secrets
import uuid
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

import jwt
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

from shared.errors import AuthenticationError

ISSUER = "telemed"
AUDIENCE = "telemed-api"
ALGORITHM = "EdDSA"


@dataclass(frozen=True)
class Claims:
    """The verified contents of an access token."""

    subject_kind: str
    subject_id: uuid.UUID
    role: str
    expires_at: datetime
    token_id: str


def issue_access_token(
    key: Ed25519PrivateKey,
    *,
    subject_kind: str,
    subject_id: uuid.UUID,
    role: str,
    ttl: timedelta,
    now: datetime | None = None,
) -> str:
    """Sign an access token valid for ``ttl``."""
    now = now or datetime.now(UTC)
    payload = {
        "iss": ISSUER,
        "aud": AUDIENCE,
        "sub": f"{subject_kind}:{subject_id}",
        "role": role,
        "iat": int(now.timestamp()),
        "exp": int((now + ttl).timestamp()),
        "jti": secrets.token_hex(8),
    }
    return jwt.encode(payload, key, algorithm=ALGORITHM)


def verify_access_token(key: Ed25519PublicKey, token: str) -> Claims:
    """Check signature, issuer, audience and expiry; raise :class:`AuthenticationError`."""
    try:
        payload = jwt.decode(
            token,
            key,
            algorithms=[ALGORITHM],
            audience=AUDIENCE,
            issuer=ISSUER,
            options={"require": ["exp", "iat", "sub", "aud", "iss"]},
        )
    except jwt.ExpiredSignatureError as exc:
        raise AuthenticationError("access token expired", code="token_expired") from exc
    except jwt.PyJWTError as exc:
        raise AuthenticationError("access token is not valid", code="token_invalid") from exc
    kind, _, raw_id = str(payload["sub"]).partition(":")
    try:
        subject_id = uuid.UUID(raw_id)
    except ValueError as exc:
        raise AuthenticationError("access token is not valid", code="token_invalid") from exc
    if kind not in ("user", "robot") or not isinstance(payload.get("role"), str):
        raise AuthenticationError("access token is not valid", code="token_invalid")
    return Claims(
        subject_kind=kind,
        subject_id=subject_id,
        role=payload["role"],
        expires_at=datetime.fromtimestamp(payload["exp"], UTC),
        token_id=str(payload.get("jti", "")),
    )


def new_refresh_token() -> tuple[str, str]:
    """A fresh refresh token and the SHA-256 hex digest to store."""
    token = secrets.token_urlsafe(32)
    return token, hash_refresh_token(token)


def hash_refresh_token(token: str) -> str:
    return hashlib.sha256(token.encode()).hexdigest()
