"""The tamper-evident audit chain (pure functions, no I/O).

Each audit entry is serialised canonically (sorted-key compact JSON of its fields) and
authenticated with HMAC-SHA256 under the server's audit key, over the previous entry's MAC
followed by the entry::

    mac_n = HMAC(K, mac_{n-1} || canonical(entry_n)),  mac_0 = 32 zero bytes

Entries carry a gap-free sequence number. Changing an entry breaks its MAC; deleting or
inserting one breaks the sequence or the link to the next. Without the key an attacker with
database access cannot forge a consistent chain. Truncating the newest entries, or
rewriting the chain with the key, is found only against heads kept outside the database:
:class:`Anchor` (``seq`` and ``mac`` of an entry: the head log and signed checkpoints of
:mod:`shared.security.checkpoint`, or a head the operator kept), which :func:`verify_chain`
checks: an anchor past the chain's end means entries were cut off, one whose MAC differs
means the chain was rewritten.
"""

from __future__ import annotations

import hashlib
import hmac
import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

GENESIS_MAC = "0" * 64

#: The fields covered by the MAC, in the order they are documented.
CHAINED_FIELDS = (
    "seq",
    "recorded_at",
    "actor_kind",
    "actor_id",
    "actor_role",
    "action",
    "entity_type",
    "entity_id",
    "patient_id",
    "outcome",
    "break_glass",
    "reason",
    "request_id",
    "source_ip",
    "detail",
)


def _normalise(value: Any) -> Any:
    if isinstance(value, datetime):
        if value.tzinfo is None:
            value = value.replace(tzinfo=UTC)
        return value.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%S.%fZ")
    if isinstance(value, Mapping):
        return {str(k): _normalise(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_normalise(v) for v in value]
    if value is None or isinstance(value, bool | int | float | str):
        return value
    return str(value)  # UUIDs, enums


def canonical(entry: Mapping[str, Any]) -> bytes:
    """Canonical bytes of an entry's chained fields (UTF-8 JSON, sorted keys, compact)."""
    body = {name: _normalise(entry.get(name)) for name in CHAINED_FIELDS}
    return json.dumps(body, sort_keys=True, separators=(",", ":"), ensure_ascii=False).encode()


def chain_mac(key: bytes, prev_mac: str, entry: Mapping[str, Any]) -> str:
    """The hex MAC of ``entry`` linked to ``prev_mac`` (hex)."""
    return hmac.new(key, bytes.fromhex(prev_mac) + canonical(entry), hashlib.sha256).hexdigest()


@dataclass(frozen=True)
class Anchor:
    """A head kept outside the database: entry ``seq`` had MAC ``mac``.

    Attributes
    ----------
    seq : int
        The entry's sequence number (>= 1).
    mac : str
        Its MAC (64 hex digits).
    source : str
        Where it comes from, for the report (``head log line 12``, ``--expect-head`` ...).
    """

    seq: int
    mac: str
    source: str


@dataclass(frozen=True)
class ChainReport:
    """Outcome of :func:`verify_chain`.

    Attributes
    ----------
    entries : int
        Entries checked.
    head_seq, head_mac : int, str
        The newest entry's sequence number and MAC (anchor these outside the database).
    problems : list of str
        One line per defect, empty when the chain is intact.
    anchors_checked : int
        Anchors the chain was checked against.
    anchors_failed : tuple of Anchor
        Those the chain contradicts (each also in ``problems``).
    """

    entries: int
    head_seq: int
    head_mac: str
    problems: list[str]
    anchors_checked: int = 0
    anchors_failed: tuple[Anchor, ...] = ()

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_chain(
    key: bytes, entries: Iterable[Mapping[str, Any]], anchors: Sequence[Anchor] = ()
) -> ChainReport:
    """Check a chain given in ascending ``seq`` order, and against ``anchors``.

    Each mapping holds the :data:`CHAINED_FIELDS` plus ``prev_mac`` and ``mac`` as stored.
    Every defect is reported, not only the first: an anchor past the chain's head means its
    newest entries were cut off (``tail truncated``), an anchor whose entry has another MAC
    that the chain was rewritten (with the key) or the anchor forged.
    """
    problems: list[str] = []
    expected_prev = GENESIS_MAC
    expected_seq = 1
    count = 0
    last_seq, last_mac = 0, GENESIS_MAC
    wanted = {a.seq for a in anchors}
    stored: dict[int, str] = {}
    for entry in entries:
        count += 1
        seq = int(entry["seq"])
        if seq != expected_seq:
            problems.append(f"seq {seq}: expected seq {expected_seq} (entry missing or inserted)")
        if entry["prev_mac"] != expected_prev:
            problems.append(f"seq {seq}: link to the previous entry is broken")
        recomputed = chain_mac(key, entry["prev_mac"], entry)
        if not hmac.compare_digest(recomputed, entry["mac"]):
            problems.append(f"seq {seq}: MAC mismatch (entry modified or forged)")
        if seq in wanted:
            stored[seq] = entry["mac"]
        expected_prev = entry["mac"]
        expected_seq = seq + 1
        last_seq, last_mac = seq, entry["mac"]
    failed: list[Anchor] = []
    for anchor in anchors:
        before = len(problems)
        if anchor.seq > last_seq:
            problems.append(
                f"{anchor.source}: seq {anchor.seq} is past the chain's head {last_seq} "
                "(tail truncated)"
            )
        elif anchor.seq not in stored:
            problems.append(f"{anchor.source}: seq {anchor.seq} is missing from the chain")
        elif not hmac.compare_digest(stored[anchor.seq], anchor.mac):
            problems.append(
                f"{anchor.source}: seq {anchor.seq} has another MAC in the database "
                "(chain rewritten)"
            )
        if len(problems) > before:
            failed.append(anchor)
    return ChainReport(
        entries=count,
        head_seq=last_seq,
        head_mac=last_mac,
        problems=problems,
        anchors_checked=len(anchors),
        anchors_failed=tuple(failed),
    )
