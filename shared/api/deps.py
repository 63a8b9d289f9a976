"""Request dependencies: the unit of work, the signed-in principal, the audit recorder.

They read the running service from ``request.app.state.ctx``: any object with the
attributes of :class:`ServiceContext` (each service has its own, richer context).
Routes commit explicitly (``await audit.commit()``) once their work and its audit entry are
both staged; anything raised before that rolls the whole request back.
"""

from __future__ import annotations

import uuid
from collections.abc import AsyncIterator, Iterable
from dataclasses import dataclass, field
from typing import Annotated, Any, Protocol

from fastapi import Depends, Request
from sqlalchemy.ext.asyncio import AsyncSession, async_sessionmaker

from shared.db import Robot, Role, User
from shared.db.audit import AuditAction, AuditOutcome, AuditWriter, append_audit
from shared.errors import AccessDenied, AuthenticationError
from shared.security.keys import Keyring
from shared.security.tokens import Claims

#: The role of every robot principal.
ROBOT_ROLE = "robot"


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
    """

    db: AsyncSession
    ctx: ServiceContext
    principal: Principal | None
    request_id: str | None
    source_ip: str | None
    deferred: list[dict[str, Any]] = field(default_factory=list)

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
            Further facts (never patient data).
        """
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
) -> AuditRecorder:
    """The audit recorder of a signed-in request."""
    return _recorder(request, db, ctx, principal)


async def get_anonymous_audit(request: Request, db: DbDep, ctx: ContextDep) -> AuditRecorder:
    """The audit recorder of a request made before sign-in (the token endpoints)."""
    return _recorder(request, db, ctx, None)


AuditDep = Annotated[AuditRecorder, Depends(get_audit)]
AnonymousAuditDep = Annotated[AuditRecorder, Depends(get_anonymous_audit)]
