"""Sign-in: OAuth2 token endpoint (password, client credentials, refresh), refresh, logout."""

from __future__ import annotations

import logging
import uuid
from typing import Annotated, Literal

from fastapi import APIRouter, Form, Request
from sqlalchemy import select

from admin import signin
from admin.api.deps import CtxDep
from admin.schemas import Me, RefreshRequest, TokenPair
from shared.api.deps import (
    ROBOT_ROLE,
    AnonymousAuditDep,
    AuditDep,
    AuditRecorder,
    DbDep,
    Principal,
    PrincipalDep,
)
from shared.api.problems import TooManyRequests, problem_responses
from shared.db import Robot, SubjectKind, User, utcnow
from shared.db.audit import AuditAction, AuditOutcome
from shared.errors import AuthenticationError

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/auth", tags=["auth"])

FormStr = Annotated[str | None, Form(max_length=256)]


class InvalidClient(AuthenticationError):
    def __init__(self) -> None:
        super().__init__("client authentication failed", error="invalid_client")


@router.post("/token", response_model=TokenPair, responses=problem_responses(400, 401, 422, 429))
async def token(
    request: Request,
    db: DbDep,
    ctx: CtxDep,
    audit: AnonymousAuditDep,
    grant_type: Annotated[Literal["password", "client_credentials", "refresh_token"], Form()],
    username: FormStr = None,
    password: FormStr = None,
    client_id: FormStr = None,
    client_secret: FormStr = None,
    refresh_token: FormStr = None,
) -> TokenPair:
    """Obtain tokens (RFC 6749): staff by password, robots by client credentials.

    Every failed password sign-in gets the same answer after the same work; an address
    with too many failures in a row is held back (429 with ``Retry-After``).
    """
    if grant_type == "refresh_token":
        return await _refresh(db, ctx, audit, refresh_token or "")
    family = uuid.uuid4()  # the new sign-in (refresh token family), named in its audit entry
    if grant_type == "password":
        throttle: signin.AddressThrottle = request.app.state.sign_in_throttle
        host = request.client.host if request.client else None
        wait = throttle.retry_after(host)
        if wait > 0:
            raise TooManyRequests(
                "too many failed sign-ins from this address; try again later",
                retry_after_s=throttle.whole_seconds(wait),
            )
        hold = throttle.attempt(host)  # a failure until it succeeds (parallel attempts)
        user = await db.scalar(select(User).where(User.username == (username or "")))
        # Always verify (a missing account against a dummy hash), locked or not: equal work.
        ok = await ctx.passwords.verify_async(user.password_hash if user else None, password or "")
        locked = user is not None and user.locked_until is not None and user.locked_until > utcnow()
        if user is None or not ok or not user.active or locked:
            if user is not None and not ok and not locked:
                signin.count_failure(user, ctx.settings)
            if hold:
                logger.warning(
                    "sign-in: address %s held for %.0f s after failed sign-ins in a row",
                    signin.address_key(host),
                    hold,
                )
            detail: dict[str, object] = {"grant": "password", "username": username}
            if locked:
                detail["locked"] = True
            await audit.record(
                AuditAction.execute,
                "Session",
                user.id if user else None,
                outcome=AuditOutcome.failure,
                detail=detail,
            )
            await audit.commit()
            raise signin.InvalidGrant(signin.SIGN_IN_FAILED)
        throttle.success(host)
        user.failed_sign_ins, user.locked_until = 0, None
        pair = await signin.issue(
            db,
            ctx.settings,
            ctx.keys,
            kind=SubjectKind.user,
            subject_id=user.id,
            role=user.role.value,
            family_id=family,
        )
        audit.principal = Principal(SubjectKind.user.value, user.id, user.role.value)
    else:
        robot = await db.scalar(select(Robot).where(Robot.serial_number == (client_id or "")))
        ok = await ctx.passwords.verify_async(
            robot.secret_hash if robot else None, client_secret or ""
        )
        if robot is None or not ok or not robot.active:
            await audit.record(
                AuditAction.execute,
                "Session",
                outcome=AuditOutcome.failure,
                detail={"grant": "client_credentials", "client_id": client_id},
            )
            await audit.commit()
            raise InvalidClient()
        pair = await signin.issue(
            db,
            ctx.settings,
            ctx.keys,
            kind=SubjectKind.robot,
            subject_id=robot.id,
            role=ROBOT_ROLE,
            family_id=family,
        )
        audit.principal = Principal(SubjectKind.robot.value, robot.id, ROBOT_ROLE)
    await audit.session_event("sign_in", sign_in_id=family, detail={"grant": grant_type})
    await audit.commit()
    return pair


async def _refresh(db: DbDep, ctx: CtxDep, audit: AuditRecorder, token_value: str) -> TokenPair:
    row = await signin.redeem(db, token_value, audit)
    if row.subject_kind == SubjectKind.robot:
        robot = await db.get(Robot, row.subject_id)
        active, role = (robot is not None and robot.active), ROBOT_ROLE
    else:
        user = await db.get(User, row.subject_id)
        active, role = (user is not None and user.active), (user.role.value if user else "")
    if not active:
        raise signin.InvalidGrant("account deactivated")
    pair = await signin.issue(
        db,
        ctx.settings,
        ctx.keys,
        kind=row.subject_kind,
        subject_id=row.subject_id,
        role=role,
        family_id=row.family_id,
        absolute_expires_at=row.absolute_expires_at,
    )
    await audit.session_event("refresh", row, role=role)
    await audit.commit()
    return pair


@router.post("/refresh", response_model=TokenPair, responses=problem_responses(400, 422))
async def refresh(
    body: RefreshRequest, db: DbDep, ctx: CtxDep, audit: AnonymousAuditDep
) -> TokenPair:
    """Rotate a refresh token (JSON body) and get a new access token."""
    return await _refresh(db, ctx, audit, body.refresh_token)


@router.post("/logout", status_code=204, responses=problem_responses(400, 401, 422))
async def logout(body: RefreshRequest, db: DbDep, audit: AuditDep) -> None:
    """End the sign-in that ``refresh_token`` belongs to."""
    row = await signin.redeem(db, body.refresh_token, audit)
    if row.subject_id != (audit.principal.id if audit.principal else None):
        raise signin.InvalidGrant("refresh token belongs to another sign-in")
    await signin.revoke_family(db, row.family_id)
    await audit.session_event("logout", row)
    await audit.commit()


@router.get("/me", response_model=Me, responses=problem_responses(401))
async def me(principal: PrincipalDep) -> Me:
    """Who the access token belongs to."""
    return Me(kind=principal.kind, id=principal.id, role=principal.role)
