"""Sign-in events are audited: refresh, reuse detection, automatic logoff, logout.

Issue 13: refresh, reuse detection and the end of a sign-in left no entry. The entries come
from :meth:`shared.api.deps.AuditRecorder.session_event`, called by the sign-in routes
(``admin/api/routes/auth.py``, ``admin/signin.py``: their owner wires the calls).
"""

from __future__ import annotations

import uuid

import httpx
import pytest
from fastapi import FastAPI
from sqlalchemy import select

from admin.config import AdminSettings
from shared.db import RefreshToken
from shared.db.audit import AuditOutcome
from tests.admin.audit_helpers import entries_since, head_seq
from tests.admin.world import World, ok
from tests.conftest import bearer, login


async def test_session_event_records_the_subject_and_the_sign_in(
    app: FastAPI, client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    from shared.api.deps import AuditRecorder, Principal

    ctx = app.state.ctx
    mark = await head_seq(settings)
    async with ctx.sessions() as db:
        row = await db.scalar(
            select(RefreshToken).where(RefreshToken.subject_id == uuid.UUID(world["doc1"]))
        )
        assert row is not None
        audit = AuditRecorder(db=db, ctx=ctx, principal=None, request_id="r1", source_ip=None)
        await audit.session_event("refresh", row, role="physician")
        await audit.session_event("reuse_detected", row, outcome=AuditOutcome.denied)
        audit.principal = Principal("user", row.subject_id, "physician")
        await audit.session_event("sign_in", sign_in_id=row.family_id, detail={"grant": "x"})
        with pytest.raises(ValueError, match="unknown sign-in event"):
            await audit.session_event("rebooted", row)
        await audit.commit()
        family = str(row.family_id)
    refresh, reuse, sign_in = await entries_since(settings, mark)
    for entry in (refresh, reuse, sign_in):
        assert entry["actor_kind"] == "user" and entry["actor_id"] == world["doc1"]
        assert entry["action"] == "E" and entry["entity_type"] == "Session"
        assert entry["entity_id"] == family and entry["request_id"] == "r1"
    assert refresh["actor_role"] == "physician" and refresh["outcome"] == "success"
    assert refresh["detail"] == {"event": "refresh"}
    assert reuse["outcome"] == "denied" and reuse["detail"] == {"event": "reuse_detected"}
    assert sign_in["actor_role"] == "physician"
    assert sign_in["detail"] == {"event": "sign_in", "grant": "x"}


async def test_refresh_reuse_and_logout_are_audited(
    client: httpx.AsyncClient, world: World, settings: AdminSettings
) -> None:
    mark = await head_seq(settings)
    first = await login(client, "nurse1")
    second = await ok(
        await client.post("/auth/refresh", json={"refresh_token": first["refresh_token"]})
    )
    replay = await client.post("/auth/refresh", json={"refresh_token": first["refresh_token"]})
    assert replay.status_code == 400
    third = await login(client, "nurse1")
    r = await client.post(
        "/auth/logout",
        headers=bearer(third["access_token"]),
        json={"refresh_token": third["refresh_token"]},
    )
    assert r.status_code == 204
    assert second["refresh_token"]
    events = {
        (e["detail"] or {}).get("event"): e
        for e in await entries_since(settings, mark)
        if e["entity_type"] == "Session"
    }
    for name in ("sign_in", "refresh", "reuse_detected", "logout"):
        assert name in events, sorted(k for k in events if k)
        assert events[name]["actor_id"] == world["nurse1"], name
        assert events[name]["entity_id"] is not None, name
    assert events["refresh"]["entity_id"] == events["reuse_detected"]["entity_id"]
    assert events["reuse_detected"]["outcome"] == "denied"
    assert events["logout"]["entity_id"] != events["refresh"]["entity_id"]
