"""Sign-in sessions: issuing, rotating and revoking refresh tokens.

A sign-in is a *family* of refresh tokens. Each refresh rotates the token (the old one is
revoked, a new one issued in the same family) and slides the idle deadline; presenting a
revoked token again means it was copied, so the whole family is revoked (RFC 6819 5.2.2.3).

Every access token names its sign-in (claim :data:`~shared.api.authn.SESSION_CLAIM`, the
family id); the door refuses it as soon as the sign-in ends (logout, reuse detection,
deactivation, automatic logoff), in every service that shares the records database.
"""

from __future__ import annotations

import ipaddress
import logging
import math
import secrets
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta

import jwt
from sqlalchemy import select, update
from sqlalchemy.ext.asyncio import AsyncSession
from sqlalchemy.orm.attributes import set_committed_value

from admin.config import AdminSettings
from admin.schemas import TokenPair
from shared.api.authn import SESSION_CLAIM
from shared.api.deps import AuditRecorder
from shared.db import RefreshToken, SubjectKind, User, utcnow
from shared.db.audit import AuditOutcome
from shared.errors import AuthenticationError
from shared.security.keys import Keyring
from shared.security.tokens import (
    ALGORITHM,
    AUDIENCE,
    ISSUER,
    hash_refresh_token,
    new_refresh_token,
)

logger = logging.getLogger(__name__)

#: The one answer of every failed password sign-in (unknown user, wrong password,
#: deactivated or locked account): nothing tells them apart.
SIGN_IN_FAILED = "wrong username or password, or the account is deactivated or locked"


class InvalidGrant(AuthenticationError):
    """RFC 6749 section 5.2 ``invalid_grant``: answered 400, not 401."""

    status = 400
    title = "Invalid grant"
    slug = "invalid-grant"

    def __init__(self, detail: str) -> None:
        super().__init__(detail, error="invalid_grant")


async def issue(
    db: AsyncSession,
    settings: AdminSettings,
    keys: Keyring,
    *,
    kind: SubjectKind,
    subject_id: uuid.UUID,
    role: str,
    family_id: uuid.UUID | None = None,
    absolute_expires_at: datetime | None = None,
) -> TokenPair:
    """Stage a refresh token and sign an access token for the subject."""
    now = utcnow()
    token, digest = new_refresh_token()
    absolute = absolute_expires_at or now + timedelta(seconds=settings.refresh_absolute_s)
    idle = min(now + timedelta(seconds=settings.refresh_idle_s), absolute)
    family = family_id or uuid.uuid4()
    db.add(
        RefreshToken(
            token_hash=digest,
            subject_kind=kind,
            subject_id=subject_id,
            family_id=family,
            issued_at=now,
            idle_expires_at=idle,
            absolute_expires_at=absolute,
        )
    )
    access = _access_token(
        keys,
        kind=kind,
        subject_id=subject_id,
        role=role,
        session_id=family,
        settings=settings,
        now=now,
    )
    return TokenPair(
        access_token=access,
        expires_in=settings.access_token_ttl_s,
        refresh_token=token,
        refresh_expires_in=int((idle - now).total_seconds()),
    )


def _access_token(
    keys: Keyring,
    *,
    kind: SubjectKind,
    subject_id: uuid.UUID,
    role: str,
    session_id: uuid.UUID,
    settings: AdminSettings,
    now: datetime,
) -> str:
    """The claims of :func:`shared.security.tokens.issue_access_token`, plus the sign-in."""
    payload = {
        "iss": ISSUER,
        "aud": AUDIENCE,
        "sub": f"{kind.value}:{subject_id}",
        "role": role,
        "iat": int(now.timestamp()),
        "exp": int((now + settings.access_token_ttl).timestamp()),
        "jti": secrets.token_hex(8),
        SESSION_CLAIM: str(session_id),
    }
    return jwt.encode(payload, keys.signing_key, algorithm=ALGORITHM)


async def redeem(db: AsyncSession, token: str, audit: AuditRecorder | None = None) -> RefreshToken:
    """Revoke a live refresh token and return it, or raise ``invalid_grant``.

    The revocation is one conditional ``UPDATE ... WHERE revoked_at IS NULL``: of parallel
    redemptions of one token exactly one changes the row (on PostgreSQL the others wait for
    its row lock, then find it revoked), and the others are treated as reuse.

    With ``audit``, the end of a sign-in found here is recorded and committed before the
    refusal: ``expired`` (automatic logoff, ``failure``) and ``reuse_detected`` (the
    family revoked, ``denied``).
    """
    row = await db.scalar(
        select(RefreshToken).where(RefreshToken.token_hash == hash_refresh_token(token))
    )
    now = utcnow()
    if row is None:
        raise InvalidGrant("refresh token is not valid")
    if row.revoked_at is None and (row.idle_expires_at <= now or row.absolute_expires_at <= now):
        if audit is not None:
            await audit.session_event("expired", row, outcome=AuditOutcome.failure)
            await audit.commit()
        raise InvalidGrant("the sign-in expired (automatic logoff)")
    won = False
    if row.revoked_at is None:
        result = await db.execute(
            update(RefreshToken)
            .where(RefreshToken.id == row.id, RefreshToken.revoked_at.is_(None))
            .values(revoked_at=now)
            .execution_options(synchronize_session=False)
        )
        won = getattr(result, "rowcount", 0) == 1
    if not won:
        await revoke_family(db, row.family_id)
        if audit is not None:
            await audit.session_event("reuse_detected", row, outcome=AuditOutcome.denied)
        await db.commit()
        raise InvalidGrant("refresh token was already used; the sign-in is ended")
    set_committed_value(row, "revoked_at", now)  # as stored; no second UPDATE
    return row


def count_failure(user: User, settings: AdminSettings) -> None:
    """One more wrong password: past ``sign_in_lock_failures`` in a row (a sustained attack,
    since one address is held back long before), lock the account for a while and alert."""
    user.failed_sign_ins += 1
    if user.failed_sign_ins >= settings.sign_in_lock_failures:
        logger.warning(
            "sign-in: account %s locked for %d s after %d wrong passwords in a row "
            "(a sustained attack?)",
            user.id,
            settings.sign_in_lockout_s,
            user.failed_sign_ins,
        )
        user.failed_sign_ins = 0
        user.locked_until = utcnow() + timedelta(seconds=settings.sign_in_lockout_s)


def address_key(host: str | None) -> str:
    """Whom the throttle counts: the client's IPv4 address, or its IPv6 /64 (one host
    commonly holds a whole /64)."""
    try:
        ip = ipaddress.ip_address(host or "")
    except ValueError:
        return host or "unknown"
    if isinstance(ip, ipaddress.IPv6Address):
        if ip.ipv4_mapped is not None:
            return str(ip.ipv4_mapped)
        return str(ipaddress.IPv6Network((ip, 64), strict=False))
    return str(ip)


@dataclass
class _Address:
    failures: int = 0
    held_until: float = 0.0
    last_failure: float = 0.0


class AddressThrottle:
    """Failed sign-ins in a row per client address, with an exponential back-off.

    An attempt counts as a failure from its start (:meth:`attempt`) until it succeeds
    (:meth:`success`), so parallel attempts cannot slip through before the first is judged.
    The ``free``-th failure in a row and each later one hold the address for
    ``base_s * 2 ** (n - free)`` seconds, at most ``max_s``; :meth:`retry_after` tells how
    long a hold has left. An address without a failure for ``forget_s`` starts afresh.

    Parameters
    ----------
    free : int
        Failures in a row before the first hold.
    base_s, max_s : float
        First and longest hold, seconds.
    forget_s : float, optional
        Quiet time after which an address's count is dropped (default: ``max(3600, 2 *
        max_s)``).
    max_addresses : int, optional
        Addresses remembered at most (the least recently failed are forgotten first).
    clock : callable, optional
        Monotonic seconds (tests use a virtual clock).

    Notes
    -----
    The counts live in the process: each worker of ``admin serve --workers N`` counts its
    own. The account lock (in the database) covers what slips through.
    """

    def __init__(
        self,
        free: int,
        base_s: float,
        max_s: float,
        *,
        forget_s: float | None = None,
        max_addresses: int = 100_000,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.free, self.base_s, self.max_s = free, base_s, max_s
        self.forget_s = forget_s if forget_s is not None else max(3600.0, 2 * max_s)
        self.max_addresses = max_addresses
        self.clock = clock
        self._addresses: OrderedDict[str, _Address] = OrderedDict()

    def retry_after(self, host: str | None) -> float:
        """Seconds the address is still held (0: it may try)."""
        entry = self._addresses.get(address_key(host))
        return 0.0 if entry is None else max(0.0, entry.held_until - self.clock())

    def attempt(self, host: str | None) -> float:
        """Count a new attempt as a failure until it succeeds; the hold it starts (s)."""
        key, now = address_key(host), self.clock()
        entry = self._addresses.pop(key, None) or _Address()
        if now - entry.last_failure > self.forget_s:
            entry = _Address()
        entry.failures += 1
        entry.last_failure = now
        hold = 0.0
        if entry.failures >= self.free:
            hold = min(self.max_s, self.base_s * 2.0 ** (entry.failures - self.free))
            entry.held_until = now + hold
        self._addresses[key] = entry
        while len(self._addresses) > self.max_addresses:
            self._addresses.popitem(last=False)
        return hold

    def success(self, host: str | None) -> None:
        """The attempt succeeded: the address starts afresh."""
        self._addresses.pop(address_key(host), None)

    @staticmethod
    def whole_seconds(wait: float) -> int:
        """A hold as a ``Retry-After`` value."""
        return max(1, math.ceil(wait))


async def revoke_family(db: AsyncSession, family_id: uuid.UUID) -> None:
    await db.execute(
        update(RefreshToken)
        .where(RefreshToken.family_id == family_id, RefreshToken.revoked_at.is_(None))
        .values(revoked_at=utcnow())
    )


async def revoke_subject(db: AsyncSession, subject_id: uuid.UUID) -> None:
    """End every sign-in of an account or robot (deactivation, credential rotation)."""
    await db.execute(
        update(RefreshToken)
        .where(RefreshToken.subject_id == subject_id, RefreshToken.revoked_at.is_(None))
        .values(revoked_at=utcnow())
    )
