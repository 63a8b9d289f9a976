"""The admin service's context and its dependency.

The request dependencies every service shares (database session, principal, role checks,
audit recorder) are in :mod:`shared.api.deps`; they read the same ``app.state.ctx``, which
satisfies :class:`shared.api.deps.ServiceContext`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated

from fastapi import Depends, Request
from sqlalchemy.ext.asyncio import AsyncSession, async_sessionmaker

from admin.config import AdminSettings
from shared.db.audit import AuditWriter
from shared.security.keys import Keyring
from shared.security.passwords import Passwords


@dataclass
class AppContext:
    """What the running admin service holds (``app.state.ctx``).

    Attributes
    ----------
    settings : AdminSettings
        The service's options.
    keys : Keyring
        Token signing, audit chain and key-encryption keys.
    passwords : Passwords
        Password hashing with the configured cost.
    sessions : async_sessionmaker of AsyncSession
        Database sessions.
    audit_writer : AuditWriter
        Group commit of the audit entries of reads.
    """

    settings: AdminSettings
    keys: Keyring
    passwords: Passwords
    sessions: async_sessionmaker[AsyncSession]
    audit_writer: AuditWriter


def get_ctx(request: Request) -> AppContext:
    """The running admin service's context."""
    ctx: AppContext = request.app.state.ctx
    return ctx


CtxDep = Annotated[AppContext, Depends(get_ctx)]
