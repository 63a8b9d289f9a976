"""Scrubbing: read back every object the database expects and check it end to end.

An object that is absent is reported ``missing``; one that fails to open (truncated,
unknown format, failed authentication) or whose plaintext SHA-256 differs from the record
is reported ``corrupt`` and moved to ``quarantine/<key>``. Reports carry keys only (no PHI).
"""

from __future__ import annotations

import hmac
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Any

from file_server.storage.base import BlobMissing, BlobStore, IntegrityError
from file_server.storage.sealing import open_object, sha256_hex


@dataclass(frozen=True, slots=True)
class ObjectRecord:
    """What the database (``media_segment``) says is stored.

    Attributes
    ----------
    key : str
        The storage key.
    object_id, visit_id : str
        Bound into the sealed object as associated data.
    sha256 : str
        Hex SHA-256 of the plaintext.
    size : int
        Plaintext size in bytes (informational: the verdict rests on the SHA-256).
    """

    key: str
    object_id: str
    visit_id: str
    sha256: str
    size: int


@dataclass(slots=True)
class ScrubReport:
    """The outcome of a scrub.

    Attributes
    ----------
    objects : int
        Objects read (present ones, healthy or corrupt).
    bytes : int
        Stored (sealed) bytes read.
    corrupt : list of str
        Keys of objects that failed the check, now quarantined.
    missing : list of str
        Keys the database names that the store lacks.
    """

    objects: int = 0
    bytes: int = 0
    corrupt: list[str] = field(default_factory=list)
    missing: list[str] = field(default_factory=list)

    def as_json(self) -> dict[str, Any]:
        """``{"objects": N, "bytes": B, "corrupt": [...], "missing": [...]}``."""
        return {
            "objects": self.objects,
            "bytes": self.bytes,
            "corrupt": list(self.corrupt),
            "missing": list(self.missing),
        }


async def scrub(store: BlobStore, kek: bytes, expected: Iterable[ObjectRecord]) -> ScrubReport:
    """Check each expected object: open it under ``kek`` and compare its SHA-256.

    Objects are read one at a time (memory: one object). Storage errors other than a
    missing object propagate: a scrub that cannot read is not evidence of corruption.
    """
    report = ScrubReport()
    for record in expected:
        try:
            sealed = await store.get(record.key)
        except BlobMissing:
            report.missing.append(record.key)
            continue
        report.objects += 1
        report.bytes += len(sealed)
        try:
            plaintext = open_object(kek, record.object_id, record.visit_id, sealed)
            healthy = hmac.compare_digest(sha256_hex(plaintext), record.sha256.lower())
        except IntegrityError:
            healthy = False
        if not healthy:
            await store.quarantine(record.key)
            report.corrupt.append(record.key)
    return report
