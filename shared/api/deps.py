"""Request dependencies: the unit of work, the signed-in principal, the audit recorder.

They read the running service from ``request.app.state.ctx``: any object with the
attributes of :class:`ServiceContext` (each service has its own, richer context).
Routes commit explicitly (``await audit.commit()``) once their work and its audit entry are
both staged; anything raised before that rolls the whole request back.

A router of patient data declares ``dependencies=[audit_refusals(...)]``: then every refusal
of its requests (:class:`~shared.errors.AccessDenied`, :class:`~shared.errors.NotFoundError`,
including the role checks of :func:`require`) is recorded as ``denied``, with the patient
of the record asked for, unless the route recorded it already (:func:`audit_denial`).
"""

from __future__ import annotations

import logging
import uuid
from collections.abc import AsyncIterator, Awaitable, Callable, Iterable
from dataclasses import dataclass, field
from typing import Annotated, Any, Protocol

from fastapi import Depends, Request
from sqlalchemy import select
from sqlalchemy.ext.asyncio import AsyncSession, async_sessionmaker

from shared.db import RefreshToken, Robot, Role, User
from shared.db.audit import (
    TYPED_IDENTIFIERS,
    AuditAction,
    AuditOutcome,
    AuditWriter,
    append_audit,
    typed_identifier_digest,
)
from shared.errors import AccessDenied, AuthenticationError, NotFoundError
from shared.security.keys import Keyring
from shared.security.tokens import Claims

logger = logging.getLogger(__name__)

#: The role of every robot principal.
ROBOT_ROLE = "robot"

#: What :meth:`AuditRecorder.session_event` records (``detail.event`` of a ``Session`` entry).
SESSION_EVENTS = frozenset(
    {
        "sign_in",  # a password or client-credentials grant succeeded
        "refresh",  # a refresh token was rotated
        "expired",  # a refresh of a sign-in past its idle or absolute deadline (logoff)
        "reuse_detected",  # a used refresh token again: the sign-in is ended
        "logout",  # the holder ended the sign-in
        "revoked",  # an admin ended it (deactivation, new credentials)
    }
)

#: The audited action of a refused request, by HTTP method.
_METHOD_ACTIONS = {
    "GET": AuditAction.read,
    "HEAD": AuditAction.read,
    "POST": AuditAction.create,
    "PUT": AuditAction.update,
    "PATCH": AuditAction.update,
    "DELETE": AuditAction.delete,
}

#: Finds the patient of a record from its id (``None``: no such record).
PatientOf = Callable[[AsyncSession, uuid.UUID], Awaitable[uuid.UUID | None]]


@dataclass(frozen=True)
class RefusalAudit:
    """How the refusals of a router's requests are recorded (:func:`audit_refusals`).

    Attributes
    ----------
    entity_type : str
        The kind of record the router serves (``Encounter`` ...).
    patient_of : PatientOf or None
        Finds the patient of the record named by the request's first path parameter.
    """

    entity_type: str
    patient_of: PatientOf | None = None


def _as_uuid(value: object) -> uuid.UUID | None:
    try:
        return uuid.UUID(str(value))
    except ValueError:
        return None


class ServiceContext(Protocol):
    """What a running service holds in ``app.state.ctx``, as far as these dependencies go.

    Attributes
    ----------
    sessions : async_sessionmaker of AsyncSession
        Database sessions, one per request.
    keys : Keyring
        The service's keys (the audit chain's key among them).
    audit_writer : AuditWriter
        Group commit of the audit entries of reads.
    """

    @property
    def sessions(self) -> async_sessionmaker[AsyncSession]: ...

    @property
    def keys(self) -> Keyring: ...

    @property
    def audit_writer(self) -> AuditWriter: ...


@dataclass(frozen=True)
class Principal:
    """Who is calling: a staff account or a robot.

    Attributes
    ----------
    kind : str
        ``"user"`` or ``"robot"``.
    id : uuid.UUID
        The account's or robot's id.
    role : str
        A :class:`~shared.db.Role` value, or :data:`ROBOT_ROLE`.
    """

    kind: str
    id: uuid.UUID
    role: str

    @property
    def is_admin(self) -> bool:
        """Whether the principal is an administrator."""
        return self.role == Role.admin

    def has_role(self, *roles: str) -> bool:
        """Whether the principal's role is one of ``roles``."""
        return self.role in roles


def get_context(request: Request) -> ServiceContext:
    """The running service's context (``request.app.state.ctx``)."""
    ctx: ServiceContext = request.app.state.ctx
    return ctx


ContextDep = Annotated[ServiceContext, Depends(get_context)]


async def get_db(ctx: ContextDep) -> AsyncIterator[AsyncSession]:
    """A database session for the request, closed (rolled back unless committed) after it."""
    async with ctx.sessions() as session:
        yield session


DbDep = Annotated[AsyncSession, Depends(get_db)]


async def get_principal(request: Request, db: DbDep) -> Principal:
    """The caller named by the verified token's claims, if still enrolled and active.

    Raises
    ------
    AuthenticationError
        No verified claims on the request, or the account or robot is gone or deactivated.
    """
    claims: Claims | None = request.state.claims if hasattr(request.state, "claims") else None
    if claims is None:  # the middleware guarantees it; kept for defence in depth
        raise AuthenticationError("a bearer access token is required", code="token_missing")
    if claims.subject_kind == "robot":
        robot = await db.get(Robot, claims.subject_id)
        if robot is None or not robot.active:
            raise AuthenticationError("robot is not enrolled or deactivated", code="inactive")
        return Principal("robot", robot.id, ROBOT_ROLE)
    user = await db.get(User, claims.subject_id)
    if user is None or not user.active:
        raise AuthenticationError("account is deactivated", code="inactive")
    return Principal("user", user.id, user.role.value)


PrincipalDep = Annotated[Principal, Depends(get_principal)]


def require(*roles: str) -> Any:
    """A dependency admitting only principals with one of ``roles``.

    Parameters
    ----------
    *roles : str
        The roles admitted.

    Returns
    -------
    Any
        A ``Depends`` marker resolving to the :class:`Principal`; others get
        :class:`~shared.errors.AccessDenied` (403).
    """

    async def _check(principal: PrincipalDep) -> Principal:
        if not principal.has_role(*roles):
            raise AccessDenied(f"this operation needs the role {' or '.join(roles)}")
        return principal

    return Depends(_check)


#: Admins only.
AdminDep = Annotated[Principal, require(Role.admin)]
#: Staff only: admins, physicians and nurses (robots read their own agenda only).
StaffDep = Annotated[Principal, require(Role.admin, Role.physician, Role.nurse)]
#: Clinicians only: physicians and nurses (clinical measurements are not the admin's).
ClinicianDep = Annotated[Principal, require(Role.physician, Role.nurse)]


@dataclass
class AuditRecorder:
    """Audit entries of the current request.

    Entries of changes (and of refusals) are appended to the request's own transaction;
    entries of successful reads wait, and :meth:`commit` writes them through the service's
    :class:`~shared.db.audit.AuditWriter` after the transaction and before the response.
    Routes therefore finish with ``await audit.commit()``.

    Attributes
    ----------
    db : AsyncSession
        The request's session.
    ctx : ServiceContext
        The running service (audit key, audit writer).
    principal : Principal or None
        The caller; ``None`` before sign-in (recorded as ``anonymous``).
    request_id : str or None
        The middleware's request id.
    source_ip : str or None
        The client's address.
    deferred : list of dict
        Entries of successful reads not yet written.
    refusals : RefusalAudit or None
        Set by :func:`audit_refusals`: refusals of this request are recorded.
    denial_recorded : bool
        The request's refusal is recorded already (:meth:`deny`).
    """

    db: AsyncSession
    ctx: ServiceContext
    principal: Principal | None
    request_id: str | None
    source_ip: str | None
    deferred: list[dict[str, Any]] = field(default_factory=list)
    refusals: RefusalAudit | None = None
    denial_recorded: bool = False

    async def record(
        self,
        action: AuditAction,
        entity_type: str,
        entity_id: Any = None,
        *,
        patient_id: uuid.UUID | None = None,
        outcome: AuditOutcome = AuditOutcome.success,
        break_glass: bool = False,
        reason: str | None = None,
        detail: dict[str, Any] | None = None,
    ) -> None:
        """Stage one audit entry (a successful read waits for :meth:`commit`).

        Parameters
        ----------
        action : AuditAction
            What was done.
        entity_type : str
            The kind of record (``Patient``, ``Device`` ...).
        entity_id : Any, optional
            The record's id (stored as text).
        patient_id : uuid.UUID, optional
            The patient whose data it is.
        outcome : AuditOutcome, optional
            ``success`` (default), ``denied`` ...
        break_glass : bool, optional
            Access under an emergency grant.
        reason : str, optional
            The grant's stated reason.
        detail : dict, optional
            Further facts (never patient data). A typed ``username`` or ``client_id`` that
            names no account is replaced by its keyed digest.
        """
        if detail and any(isinstance(detail.get(n), str) for n in TYPED_IDENTIFIERS):
            detail = await self._without_typed_text(detail)
        p = self.principal
        entry: dict[str, Any] = {
            "actor_kind": p.kind if p else "anonymous",
            "actor_id": p.id if p else None,
            "actor_role": p.role if p else None,
            "action": action,
            "entity_type": entity_type,
            "entity_id": None if entity_id is None else str(entity_id),
            "patient_id": patient_id,
            "outcome": outcome,
            "break_glass": break_glass,
            "reason": reason,
            "request_id": self.request_id,
            "source_ip": self.source_ip,
            "detail": detail,
        }
        if action == AuditAction.read and outcome == AuditOutcome.success:
            self.deferred.append(entry)
        else:
            await append_audit(self.db, self.ctx.keys.audit_key, **entry)

    async def _without_typed_text(self, detail: dict[str, Any]) -> dict[str, Any]:
        """``detail`` with each typed name (:data:`~shared.db.audit.TYPED_IDENTIFIERS`) kept
        only if it names an account (``username``) or a robot (``client_id``); otherwise a
        keyed digest (``username_hmac`` ...) stands in for it, so a password typed into the
        name field never reaches the trail."""
        out = dict(detail)
        columns = {"username": User.username, "client_id": Robot.serial_number}
        for name in TYPED_IDENTIFIERS:
            value = out.get(name)
            if not isinstance(value, str):
                continue
            column = columns[name]
            if await self.db.scalar(select(column).where(column == value).limit(1)) is None:
                del out[name]
                out[f"{name}_hmac"] = typed_identifier_digest(self.ctx.keys.audit_key, name, value)
        return out

    async def record_listing(
        self,
        entity_type: str,
        records: Iterable[tuple[uuid.UUID, Any]],
        *,
        patient_id: uuid.UUID | None = None,
        break_glass: bool = False,
        reason: str | None = None,
        detail: dict[str, Any] | None = None,
    ) -> None:
        """Stage the read of a listing: one entry per patient whose records it returned.

        "Who saw this patient's visits" is then a query on ``patient_id``, listings included.
        Each entry's ``detail`` holds ``count`` and ``ids``, the patient's records shown; an
        empty page gives one entry (the listing's patient filter, ``count`` 0).

        Parameters
        ----------
        entity_type : str
            The kind of records listed.
        records : iterable of (uuid.UUID, Any)
            ``(patient id, record id)`` of each record returned, in the response's order.
        patient_id : uuid.UUID, optional
            The listing's patient filter (recorded for an empty page).
        break_glass, reason : optional
            As for :meth:`record`.
        detail : dict, optional
            Further facts common to the listing (never patient data).
        """
        shown: dict[uuid.UUID, list[str]] = {}
        for patient, record_id in records:
            shown.setdefault(patient, []).append(str(record_id))
        if not shown:
            await self.record(
                AuditAction.read,
                entity_type,
                patient_id=patient_id,
                break_glass=break_glass,
                reason=reason,
                detail={**(detail or {}), "count": 0, "ids": []},
            )
            return
        for patient, ids in shown.items():
            await self.record(
                AuditAction.read,
                entity_type,
                patient_id=patient,
                break_glass=break_glass,
                reason=reason,
                detail={**(detail or {}), "count": len(ids), "ids": ids},
            )

    async def deny(
        self,
        action: AuditAction,
        entity_type: str,
        entity_id: Any = None,
        *,
        patient_id: uuid.UUID | None = None,
        detail: dict[str, Any] | None = None,
    ) -> None:
        """Record a refused access: the request's staged work (and reads) is dropped, the
        denial committed on the request's own session (on SQLite a second writer would wait
        for this one). Raise the refusal afterwards."""
        await self.db.rollback()
        self.deferred.clear()
        await self.record(
            action,
            entity_type,
            entity_id,
            patient_id=patient_id,
            outcome=AuditOutcome.denied,
            detail=detail,
        )
        await self.commit()
        self.denial_recorded = True

    async def record_refusal(self, request: Request, exc: Exception) -> None:
        """Record ``exc`` (a 403 or 404 of this request) as denied, where the router asks for
        it (:attr:`refusals`) and the route has not recorded it already.

        The record is the one named by the first path parameter, its patient found by
        :attr:`RefusalAudit.patient_of` (a listing: the ``patient_id`` query parameter).
        """
        if self.refusals is None or self.denial_recorded:
            return
        await self.db.rollback()
        params = list(request.path_params.values())
        entity_id = str(params[0])[:64] if params else None
        patient_id = None
        if entity_id is not None:
            record_id = _as_uuid(entity_id)
            if record_id is not None and self.refusals.patient_of is not None:
                patient_id = await self.refusals.patient_of(self.db, record_id)
        else:
            patient_id = _as_uuid(request.query_params.get("patient_id"))
        route = request.scope.get("route")
        detail: dict[str, Any] = {"status": getattr(exc, "status", None)}
        if route is not None and getattr(route, "path", None):
            detail["route"] = route.path
        await self.deny(
            _METHOD_ACTIONS.get(request.method, AuditAction.read),
            self.refusals.entity_type,
            entity_id,
            patient_id=patient_id,
            detail=detail,
        )

    async def session_event(
        self,
        event: str,
        sign_in: RefreshToken | None = None,
        *,
        sign_in_id: uuid.UUID | None = None,
        role: str | None = None,
        outcome: AuditOutcome = AuditOutcome.success,
        detail: dict[str, Any] | None = None,
    ) -> None:
        """Stage the entry of a sign-in event in the request's transaction.

        The entry is a ``Session`` execute: its actor is the sign-in's subject, its
        ``entity_id`` the sign-in (the refresh token family), ``detail.event`` the event.
        Commit with the sign-in's own change (``await audit.commit()`` or the session's).

        Parameters
        ----------
        event : str
            One of :data:`SESSION_EVENTS`.
        sign_in : RefreshToken, optional
            A refresh token of the sign-in (any of its family); ``None``: the principal's.
        sign_in_id : uuid.UUID, optional
            The sign-in (refresh family) id, where no token row is at hand (a new sign-in:
            pass the ``family_id`` given to ``signin.issue``).
        role : str, optional
            The subject's role, where known (default: the principal's, if the same).
        outcome : AuditOutcome, optional
            ``success``; ``denied`` for reuse detection, ``failure`` for an expired one.
        detail : dict, optional
            Further facts (never a token, password or typed name).

        Raises
        ------
        ValueError
            ``event`` is not one of :data:`SESSION_EVENTS`.
        """
        if event not in SESSION_EVENTS:
            raise ValueError(f"unknown sign-in event {event!r}")
        p = self.principal
        if sign_in is None:
            kind, subject, family = (
                (p.kind if p else "anonymous"),
                (p.id if p else None),
                sign_in_id,
            )
        else:
            kind, subject, family = (
                sign_in.subject_kind.value,
                sign_in.subject_id,
                sign_in.family_id,
            )
        if role is None and p is not None and p.id == subject:
            role = p.role
        if role is None and kind == ROBOT_ROLE:
            role = ROBOT_ROLE
        await append_audit(
            self.db,
            self.ctx.keys.audit_key,
            actor_kind=kind,
            actor_id=subject,
            actor_role=role,
            action=AuditAction.execute,
            entity_type="Session",
            entity_id=None if family is None else str(family),
            outcome=outcome,
            request_id=self.request_id,
            source_ip=self.source_ip,
            detail={"event": event, **(detail or {})},
        )

    async def commit(self) -> None:
        """Commit the request's transaction, then make its read entries durable."""
        await self.db.commit()
        entries, self.deferred = self.deferred, []
        await self.ctx.audit_writer.append(entries)


def _recorder(
    request: Request, db: AsyncSession, ctx: ServiceContext, principal: Principal | None
) -> AuditRecorder:
    return AuditRecorder(
        db=db,
        ctx=ctx,
        principal=principal,
        request_id=getattr(request.state, "request_id", None),
        source_ip=request.client.host if request.client else None,
    )


async def get_audit(
    request: Request, db: DbDep, ctx: ContextDep, principal: PrincipalDep
) -> AsyncIterator[AuditRecorder]:
    """The audit recorder of a signed-in request; records its refusal where the router asks
    (:func:`audit_refusals`)."""
    recorder = _recorder(request, db, ctx, principal)
    try:
        yield recorder
    except (AccessDenied, NotFoundError) as exc:
        try:
            await recorder.record_refusal(request, exc)
        except Exception:  # the refusal stands; the missing entry is loud
            logger.exception("could not audit a refused request (%s)", request.url.path)
        raise


async def get_anonymous_audit(request: Request, db: DbDep, ctx: ContextDep) -> AuditRecorder:
    """The audit recorder of a request made before sign-in (the token endpoints)."""
    return _recorder(request, db, ctx, None)


AuditDep = Annotated[AuditRecorder, Depends(get_audit)]
AnonymousAuditDep = Annotated[AuditRecorder, Depends(get_anonymous_audit)]


def audit_refusals(entity_type: str, *, patient_of: PatientOf | None = None) -> Any:
    """A router dependency: the router's refused requests are audited as ``denied``.

    Declared on the router (``APIRouter(dependencies=[audit_refusals("Encounter", ...)])``)
    it is solved before each route's own dependencies, so the role checks' refusals are
    recorded too.

    Parameters
    ----------
    entity_type : str
        The kind of record the router serves.
    patient_of : PatientOf, optional
        Finds the patient of the record a path names, so a 404 of a record that exists
        (but is hidden from the caller) is found under its patient.
    """
    refusals = RefusalAudit(entity_type, patient_of)

    async def _audited(audit: AuditDep) -> None:
        audit.refusals = refusals

    return Depends(_audited)
