"""A failed sign-in never stores typed text that names no account (a password typed into the
username field would otherwise sit in the audit trail).

Issue 13: the failed sign-in's entry held the username as typed.
"""

from __future__ import annotations

import hashlib
import json

import httpx
import pytest

from admin.config import AdminSettings
from tests.admin.audit_helpers import entries_since, head_seq
from tests.admin.world import World

TYPED_PASSWORD = "Tr0ub4dor&3-horse-battery"  # typed into the username field by mistake


async def _failed(
    client: httpx.AsyncClient, settings: AdminSettings, data: dict[str, str]
) -> dict[str, object]:
    mark = await head_seq(settings)
    r = await client.post("/auth/token", data=data)
    assert r.status_code in (400, 401), r.text
    new = await entries_since(settings, mark)
    assert len(new) == 1 and new[0]["outcome"] == "failure", new
    return new[0]


@pytest.mark.parametrize(
    ("grant", "field"),
    [("password", "username"), ("client_credentials", "client_id")],
)
async def test_typed_text_naming_no_account_is_not_stored(
    client: httpx.AsyncClient, world: World, settings: AdminSettings, grant: str, field: str
) -> None:
    secret_field = "password" if grant == "password" else "client_secret"
    data = {"grant_type": grant, field: TYPED_PASSWORD, secret_field: "wrong-but-long-enough"}
    first = await _failed(client, settings, data)
    stored = json.dumps(first, default=str)
    assert TYPED_PASSWORD not in stored
    assert TYPED_PASSWORD.lower() not in stored.lower()
    assert hashlib.sha256(TYPED_PASSWORD.encode()).hexdigest() not in stored  # keyed, if hashed
    # The same typed text again is recognisably the same (a keyed hash), still not stored.
    second = await _failed(client, settings, data)
    assert TYPED_PASSWORD not in json.dumps(second, default=str)
    assert first["detail"] == second["detail"]


async def test_the_name_of_an_existing_account_is_kept(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    entry = await _failed(
        client,
        settings,
        {"grant_type": "password", "username": "doc1", "password": "wrong-but-long-enough"},
    )
    assert entry["detail"]["username"] == "doc1"  # type: ignore[index]
    robot = await _failed(
        client,
        settings,
        {"grant_type": "client_credentials", "client_id": "ROBOT1", "client_secret": "wrong!"},
    )
    assert robot["detail"]["client_id"] == "ROBOT1"  # type: ignore[index]
