"""The audit MAC chain detects modified, deleted, inserted and forged entries."""

from __future__ import annotations

import secrets
from datetime import UTC, datetime
from typing import Any

from shared.security.auditchain import GENESIS_MAC, chain_mac, verify_chain

KEY = secrets.token_bytes(32)


def make_chain(n: int, key: bytes = KEY) -> list[dict[str, Any]]:
    chain, prev = [], GENESIS_MAC
    for seq in range(1, n + 1):
        entry: dict[str, Any] = {
            "seq": seq,
            "recorded_at": datetime(2027, 1, 1, 0, 0, seq, tzinfo=UTC),
            "actor_kind": "user",
            "actor_id": None,
            "actor_role": "admin",
            "action": "R",
            "entity_type": "Patient",
            "entity_id": str(seq),
            "patient_id": None,
            "outcome": "success",
            "break_glass": False,
            "reason": None,
            "request_id": "r",
            "source_ip": "127.0.0.1",
            "detail": {"count": seq},
        }
        entry["prev_mac"] = prev
        entry["mac"] = prev = chain_mac(key, prev, entry)
        chain.append(entry)
    return chain


def test_intact_chain_verifies() -> None:
    report = verify_chain(KEY, make_chain(10))
    assert report.ok and report.entries == 10 and report.head_seq == 10


def test_modified_entry_is_detected() -> None:
    chain = make_chain(10)
    chain[4]["entity_id"] = "tampered"
    report = verify_chain(KEY, chain)
    assert not report.ok and report.problems == ["seq 5: MAC mismatch (entry modified or forged)"]


def test_modified_detail_is_detected() -> None:
    chain = make_chain(3)
    chain[1]["detail"] = {"count": 99}
    assert not verify_chain(KEY, chain).ok


def test_deleted_entry_is_detected() -> None:
    chain = make_chain(10)
    del chain[3]
    problems = verify_chain(KEY, chain).problems
    assert any("expected seq 4" in p for p in problems)
    assert any("link to the previous entry is broken" in p for p in problems)


def test_inserted_entry_is_detected_even_with_renumbering() -> None:
    chain = make_chain(5)
    forged = dict(chain[2], entity_id="forged")
    chain.insert(3, forged)
    for seq, entry in enumerate(chain, start=1):
        entry["seq"] = seq
    assert not verify_chain(KEY, chain).ok


def test_chain_rebuilt_without_the_key_is_detected() -> None:
    forged = make_chain(5, key=secrets.token_bytes(32))
    report = verify_chain(KEY, forged)
    assert len(report.problems) == 5
