"""What the running file server holds (``app.state.ctx``), shared by its routes."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from sqlalchemy.ext.asyncio import AsyncSession, async_sessionmaker

from file_server.config import FileServerSettings
from shared.db.audit import AuditWriter
from shared.security.keys import Keyring

if TYPE_CHECKING:
    from file_server.completion import Completion
    from file_server.ingest import Ingest
    from file_server.storage.base import BlobStore


@dataclass
class ServerContext:
    """The service's state: settings, keys, database, audit, blob store, the ingest and the
    store-and-forward notices (:class:`~file_server.completion.Completion`)."""

    settings: FileServerSettings
    keys: Keyring
    sessions: async_sessionmaker[AsyncSession]
    audit_writer: AuditWriter
    store: BlobStore
    ingest: Ingest
    admin_url: str | None
    completion: Completion
