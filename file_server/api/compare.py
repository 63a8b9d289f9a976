"""The pair "current beside previous": ``GET /visits/{id}/compare[?previous=ID]``.

Both visits' measurements side by side, as ``telemed physician compare`` and the viewer
compute them (:mod:`shared.records.comparison`, the same pure functions): each visit's
laser distance (median, with the median bounds of its tolerance intervals) and its latest
wound measurement (area, infection grade, ...), the change between them, and the
patient's healing progress up to the current visit (:func:`shared.wound.progress.progress`
through :func:`shared.records.comparison.area_history`: PAR since the first visit, decay,
predicted healing day with its 90 % interval, the 4-week rule). For each camera both
visits hold, where to fetch the pair of frames: each visit's first key frame (key units
carry the ROI mask) with its frame and ROI mask paths.

``previous`` defaults to the visit's previous one (``GET /visits/{id}``'s
``previous_visit``: the same patient's latest earlier visit with media); one given must be
another visit of the same patient (422 otherwise) that the caller may see (404). Access as
every records route (:func:`file_server.api.records._visible`); one audit entry per visit
read (``view: "compare"``), each with the patient's id.
"""

from __future__ import annotations

import uuid
from typing import Annotated, Any

from fastapi import APIRouter, Query
from sqlalchemy import func, select

from file_server.api.records import VisitId, _record, _visible, visit_view
from file_server.manifest import STREAM_ORDER
from shared.api.access import visit_filter
from shared.api.deps import AuditDep, ClinicianDep, DbDep, Principal
from shared.api.problems import problem_responses
from shared.db import Encounter, MediaFrame, WoundMeasurement
from shared.db.audit import AuditAction
from shared.errors import RuleViolation
from shared.records.comparison import area_history, compare

router = APIRouter(tags=["records"], responses=problem_responses(401, 403, 404, 422))

CAMERAS = tuple(s for s in STREAM_ORDER if s.startswith("camera-"))


async def _first_keys(db: DbDep, visit_id: uuid.UUID) -> dict[str, dict[str, int]]:
    """Per camera stream: its frame count and its first key frame's index."""
    rows = await db.execute(
        select(MediaFrame.stream, func.count(), func.min(MediaFrame.frame_index))
        .where(
            MediaFrame.encounter_id == visit_id,
            MediaFrame.stream.in_(CAMERAS),
            MediaFrame.is_keyframe,
        )
        .group_by(MediaFrame.stream)
    )
    return {str(s): {"key_frames": int(n), "key_index": int(k)} for s, n, k in rows}


def _frame_ref(visit_id: uuid.UUID, stream: str, found: dict[str, int]) -> dict[str, Any]:
    k = found["key_index"]
    base = f"/visits/{visit_id}/streams/{stream}/frames/{k}"
    return {**found, "frame": base, "roi": f"{base}/roi.png"}


async def _history(
    db: DbDep, principal: Principal, visit: Encounter, flagged: bool
) -> list[dict[str, Any]]:
    """The patient's wound areas of every visit up to ``visit`` the caller may see, in the
    visit JSON's shape (what :func:`area_history` reads)."""
    query = (
        select(Encounter.id, WoundMeasurement.measured_at, WoundMeasurement.area_mm2)
        .join(WoundMeasurement, WoundMeasurement.encounter_id == Encounter.id)
        .where(
            Encounter.patient_id == visit.patient_id,
            Encounter.period_start <= visit.period_start,
        )
        .order_by(WoundMeasurement.measured_at, WoundMeasurement.id)
    )
    if not flagged:
        query = query.where(visit_filter(principal))
    views: dict[uuid.UUID, dict[str, Any]] = {}
    for vid, at, area in await db.execute(query):
        view = views.setdefault(vid, {"visit": {"id": str(vid)}, "wound": []})
        stamp = at.isoformat() if at.tzinfo else at.isoformat() + "+00:00"
        view["wound"].append({"measured_at": stamp, "area_mm2": float(area)})
    return list(views.values())


@router.get("/visits/{visit_id}/compare")
async def compare_visits(
    visit_id: VisitId,
    db: DbDep,
    principal: ClinicianDep,
    audit: AuditDep,
    previous: Annotated[
        uuid.UUID | None, Query(description="the visit to compare with (default: the previous)")
    ] = None,
) -> dict[str, Any]:
    """``{"current", "previous", "change", "healing", "progress", "cameras"}``: both
    visits' measurements (distance and interval, wound area, infection grade), the change,
    the healing progress (PAR, predicted healing day) and each camera's pair of frames."""
    visit, flagged, reason = await _visible(db, principal, audit, visit_id)
    current = (await visit_view(db, principal, visit, flagged)).model_dump(mode="json")
    before_id = previous or current["previous_visit"]
    before_visit: Encounter | None = None
    before: dict[str, Any] | None = None
    if before_id is not None:
        if uuid.UUID(str(before_id)) == visit.id:
            raise RuleViolation("previous is the visit itself", field="previous")
        before_visit, b_flagged, b_reason = await _visible(
            db, principal, audit, uuid.UUID(str(before_id))
        )
        if before_visit.patient_id != visit.patient_id:
            raise RuleViolation("previous is another patient's visit", field="previous")
        before = (await visit_view(db, principal, before_visit, b_flagged)).model_dump(mode="json")
    body = compare(current, before)
    now_w, then_w = body["current"]["wound_latest"], (body["previous"] or {}).get("wound_latest")
    body["change"]["infection_grade"] = {
        "current": now_w.get("infection_grade") if now_w else None,
        "previous": then_w.get("infection_grade") if then_w else None,
    }
    history = area_history(await _history(db, principal, visit, flagged))
    fit = history["fit"]
    body["healing"] = {
        key: (fit or {}).get(key)
        for key in ("par_pct", "healing_day", "healing_interval_days", "decay_per_day",
                    "par_4_weeks_ok")
    }  # fmt: skip
    body["progress"] = history
    keys_now = await _first_keys(db, visit.id)
    keys_then = await _first_keys(db, before_visit.id) if before_visit is not None else {}
    body["cameras"] = [
        {
            "stream": stream,
            "current": _frame_ref(visit.id, stream, keys_now[stream])
            if stream in keys_now else None,
            "previous": _frame_ref(before_visit.id, stream, keys_then[stream])
            if before_visit is not None and stream in keys_then else None,
        }
        for stream in CAMERAS
        if stream in keys_now or stream in keys_then
    ]  # fmt: skip
    if before_visit is not None:
        await audit.record(
            AuditAction.read, "Media", before_visit.id, patient_id=before_visit.patient_id,
            break_glass=b_flagged, reason=b_reason, detail={"view": "compare",
                                                           "current": str(visit.id)},
        )  # fmt: skip
    await _record(audit, visit, flagged, reason, view="compare",
                  previous=None if before_visit is None else str(before_visit.id))  # fmt: skip
    return body
