"""A visit for the hospital's EHR: a FHIR R4 ``Bundle`` (pure: the visit JSON in, a dict out).

:func:`visit_bundle` turns ``GET /visits/{id}``'s body (:class:`~file_server.api.records.
VisitView`, as JSON) into a ``collection`` Bundle of:

- one **Encounter** (``class`` v3-ActCode ``VR``, virtual: the physician is remote; status
  mapped to R4's ``EncounterStatus``: ``completed`` -> ``finished``; the patient as
  ``Patient/{id}`` with the hospital MRN as its identifier; the booking's physician
  (``ATND``) and nurse (``PART``); the period from the start and duration);
- **Observations** with UCUM units (``valueQuantity.system`` ``http://unitsofmeasure.org``):
  each patient-network sensor reading as a vital sign (LOINC 8867-4 heart rate ``/min``,
  59408-5 + 2708-6 SpO2 by pulse oximetry ``%``, 8310-5 body temperature ``Cel``); each
  laser distance (``mm``, its tolerance interval as ``low`` / ``high`` components and the
  confidence) and each wound measurement (area ``mm2`` with the projected area, length,
  width and perimeter ``mm``, redness ``1``, infection grade, tissue fractions ``%`` as
  components), coded in this system's own code system :data:`CODE_SYSTEM` (no LOINC code
  names a robot's laser distance or a 3-D wound area) with ``text``;
- one **Media** per camera stream (type ``video``, the stream's frames, duration and time
  span; the content the visit's MP4 export, ``/visits/{id}/streams/{s}/export.mp4``);
- one **DocumentReference** for the visit's manifest (every stored unit with its SHA-256).

Resource ids are UUIDs (a row's own id, else a UUID-5 of the visit and the row's place),
``fullUrl`` ``urn:uuid:ID``, and references inside the bundle use those URNs; the patient
and the practitioners are referenced, not included (the EHR holds them). URLs to media are
``base_url`` + the file server's path. Validated in the tests with the ``fhir.resources``
package's R4B models (``fhir.resources.R4B``: the R4 JSON schema from hl7.org is not
reachable here and PyPI ships no pure-R4 models for pydantic 2; the five resources used are
the same in R4 and R4B).
"""

from __future__ import annotations

import uuid
from datetime import UTC, datetime, timedelta
from typing import Any

#: This system's code system for what LOINC does not name.
CODE_SYSTEM = "urn:telemed:fhir:observation"
UCUM = "http://unitsofmeasure.org"
LOINC = "http://loinc.org"
_CATEGORY = "http://terminology.hl7.org/CodeSystem/observation-category"
_ACT_CODE = "http://terminology.hl7.org/CodeSystem/v3-ActCode"
_PARTICIPATION = "http://terminology.hl7.org/CodeSystem/v3-ParticipationType"
_MEDIA_TYPE = "http://terminology.hl7.org/CodeSystem/media-type"
#: The hospital MRN's identifier system.
MRN_SYSTEM = "urn:telemed:patient:mrn"
_STATUS = {"planned": "planned", "in-progress": "in-progress", "completed": "finished",
           "cancelled": "cancelled"}  # fmt: skip
#: Sensor codes -> (LOINC codings, display, UCUM unit).
VITALS: dict[str, tuple[list[tuple[str, str]], str]] = {
    "heart-rate": ([("8867-4", "Heart rate")], "/min"),
    "spo2": (
        [
            ("59408-5", "Oxygen saturation in Arterial blood by Pulse oximetry"),
            ("2708-6", "Oxygen saturation in Arterial blood"),
        ],
        "%",
    ),
    "body-temp": ([("8310-5", "Body temperature")], "Cel"),
}
_NS = uuid.UUID("6f1c3a52-8e0b-4c8e-9a57-3d1f2b7e6c10")


def _time(text: str) -> datetime:
    moment = datetime.fromisoformat(text.replace("Z", "+00:00"))
    return moment if moment.tzinfo else moment.replace(tzinfo=UTC)


def _fhir_time(text: str) -> str:
    return _time(text).astimezone(UTC).isoformat().replace("+00:00", "Z")


def _qty(value: float, unit: str) -> dict[str, Any]:
    return {"value": value, "unit": unit, "system": UCUM, "code": unit}


def _code(code: str, display: str) -> dict[str, Any]:
    return {"coding": [{"system": CODE_SYSTEM, "code": code, "display": display}],
            "text": display}  # fmt: skip


def _category(code: str, display: str) -> list[dict[str, Any]]:
    return [{"coding": [{"system": _CATEGORY, "code": code, "display": display}]}]


def _urn(rid: str) -> str:
    return f"urn:uuid:{rid}"


def _derived(visit: str, place: str) -> str:
    return str(uuid.uuid5(_NS, f"{visit}/{place}"))


def _observation(
    rid: str, visit: str, patient: dict[str, Any], at: str, code: dict[str, Any],
    category: list[dict[str, Any]], **value: Any,
) -> dict[str, Any]:  # fmt: skip
    if not value.get("component", True):
        value.pop("component")  # FHIR JSON has no empty arrays
    return {
        "resourceType": "Observation",
        "id": rid,
        "status": "final",
        "category": category,
        "code": code,
        "subject": patient,
        "encounter": {"reference": _urn(visit)},
        "effectiveDateTime": _fhir_time(at),
        **value,
    }


def _sensor(visit: str, patient: dict[str, Any], i: int, s: dict[str, Any]) -> dict[str, Any]:
    known = VITALS.get(s["code"])
    if known is not None:
        codings, unit = known
        code = {"coding": [{"system": LOINC, "code": c, "display": d} for c, d in codings],
                "text": codings[0][1]}  # fmt: skip
    else:
        unit = s["unit"]
        code = _code(s["code"], s["code"])
    extra: dict[str, Any] = {}
    if s.get("source"):
        extra["device"] = {"display": str(s["source"])}
    return _observation(_derived(visit, f"sensor/{i}"), visit, patient, s["measured_at"], code,
                        _category("vital-signs", "Vital Signs"),
                        valueQuantity=_qty(float(s["value"]), unit), **extra)  # fmt: skip


def _distance(visit: str, patient: dict[str, Any], i: int, d: dict[str, Any]) -> dict[str, Any]:
    components = []
    low, high = (d.get("interval_mm") or [None, None])[:2]
    for name, v in (("interval-low", low), ("interval-high", high)):
        if v is not None:
            components.append({"code": _code(f"laser-distance-{name}",
                                             f"Laser distance tolerance interval, {name[9:]}"),
                               "valueQuantity": _qty(float(v), "mm")})  # fmt: skip
    if d.get("confidence") is not None:
        components.append({"code": _code("laser-distance-confidence",
                                         "Confidence of the tolerance interval"),
                           "valueQuantity": _qty(float(d["confidence"]), "1")})  # fmt: skip
    return _observation(
        _derived(visit, f"distance/{i}"), visit, patient, d["measured_at"],
        _code("laser-distance", "Camera to skin distance (laser)"),
        _category("exam", "Exam"), valueQuantity=_qty(float(d["distance_mm"]), "mm"),
        method={"text": str(d["method"])}, component=components,
    )  # fmt: skip


_WOUND_PARTS = (
    ("projected_area_mm2", "wound-projected-area", "Wound projected area", "mm2"),
    ("length_mm", "wound-length", "Wound length", "mm"),
    ("width_mm", "wound-width", "Wound width", "mm"),
    ("perimeter_mm", "wound-perimeter", "Wound perimeter", "mm"),
    ("redness", "periwound-redness", "Periwound redness grade", "1"),
    ("periwound_delta_a", "periwound-delta-a", "Periwound excess a* (CIELAB)", "1"),
)


def _wound(visit: str, patient: dict[str, Any], w: dict[str, Any]) -> dict[str, Any]:
    components: list[dict[str, Any]] = []
    for key, code, display, unit in _WOUND_PARTS:
        if w.get(key) is not None:
            components.append({"code": _code(code, display),
                               "valueQuantity": _qty(float(w[key]), unit)})  # fmt: skip
    if w.get("infection_grade") is not None:
        components.append({"code": _code("wound-infection-grade", "Wound infection grade"),
                           "valueInteger": int(w["infection_grade"])})  # fmt: skip
    for tissue, fraction in sorted((w.get("tissue_fractions") or {}).items()):
        components.append({"code": _code(f"wound-tissue-{tissue}", f"Wound tissue: {tissue}"),
                           "valueQuantity": _qty(100.0 * float(fraction), "%")})  # fmt: skip
    return _observation(
        str(w["id"]), visit, patient, w["measured_at"], _code("wound-area", "Wound area (3-D)"),
        _category("exam", "Exam"), valueQuantity=_qty(float(w["area_mm2"]), "mm2"),
        method={"text": str(w["method"])}, component=components,
    )  # fmt: skip


def _media(visit: str, patient: dict[str, Any], s: dict[str, Any], base_url: str) -> dict[str, Any]:
    start, end = _time(s["started_at"]), _time(s["ended_at"])
    path = f"/visits/{visit}/streams/{s['stream']}/export.mp4"
    return {
        "resourceType": "Media",
        "id": _derived(visit, f"media/{s['stream']}"),
        "status": "completed",
        "type": {"coding": [{"system": _MEDIA_TYPE, "code": "video", "display": "Video"}]},
        "subject": patient,
        "encounter": {"reference": _urn(visit)},
        "createdPeriod": {"start": _fhir_time(s["started_at"]),
                          "end": _fhir_time(s["ended_at"])},
        "deviceName": s["stream"],
        "frames": int(s["frames"]),
        "duration": max(0.0, (end - start).total_seconds()),
        "content": {"contentType": "video/mp4", "url": base_url + path,
                    "title": f"{s['stream']} of the visit (H.264 MP4 export)"},
    }  # fmt: skip


def visit_bundle(
    view: dict[str, Any], base_url: str, mrn: str | None = None, now: datetime | None = None
) -> dict[str, Any]:
    """The visit as a FHIR R4 ``collection`` Bundle.

    Parameters
    ----------
    view : dict
        ``GET /visits/{id}``'s JSON.
    base_url : str
        The file server's URL (no trailing slash), for the media references.
    mrn : str, optional
        The patient's hospital MRN (the subject reference's identifier).
    now : datetime, optional
        The bundle's timestamp (default: now).

    Returns
    -------
    dict
        ``{"resourceType": "Bundle", "type": "collection", "entry": [...]}``.
    """
    v = view["visit"]
    visit = str(v["id"])
    patient: dict[str, Any] = {"reference": f"Patient/{v['patient_id']}"}
    if mrn:
        patient["identifier"] = {"system": MRN_SYSTEM, "value": mrn}
    period: dict[str, str] = {"start": _fhir_time(v["period_start"])}
    if v.get("duration_s"):
        end = _time(v["period_start"]) + timedelta(seconds=float(v["duration_s"]))
        period["end"] = end.astimezone(UTC).isoformat().replace("+00:00", "Z")

    def participant(code: str, display: str, who: str) -> dict[str, Any]:
        return {"type": [{"coding": [{"system": _PARTICIPATION, "code": code,
                                      "display": display}]}],
                "individual": {"reference": f"Practitioner/{who}"}}  # fmt: skip

    encounter: dict[str, Any] = {
        "resourceType": "Encounter",
        "id": visit,
        "status": _STATUS.get(str(v["status"]), "unknown"),
        "class": {"system": _ACT_CODE, "code": "VR", "display": "virtual"},
        "subject": patient,
        "participant": [participant("ATND", "attender", str(v["practitioner_id"])),
                        participant("PART", "Participation", str(v["nurse_id"]))],
        "period": period,
    }  # fmt: skip
    resources: list[dict[str, Any]] = [encounter]
    resources += [_distance(visit, patient, i, d) for i, d in enumerate(view.get("distance", []))]
    resources += [_wound(visit, patient, w) for w in view.get("wound", [])]
    resources += [_sensor(visit, patient, i, s) for i, s in enumerate(view.get("sensors", []))]
    resources += [_media(visit, patient, s, base_url) for s in view.get("streams", [])
                  if str(s["stream"]).startswith("camera-")]  # fmt: skip
    resources.append({
        "resourceType": "DocumentReference",
        "id": _derived(visit, "manifest"),
        "status": "current",
        "type": {"text": "Visit media manifest (every stored unit with its SHA-256)"},
        "subject": patient,
        "context": {"encounter": [{"reference": _urn(visit)}]},
        "content": [{"attachment": {"contentType": "application/json",
                                    "url": f"{base_url}/visits/{visit}/manifest",
                                    "title": "manifest"}}],
    })  # fmt: skip
    stamp = (now or datetime.now(UTC)).astimezone(UTC).isoformat().replace("+00:00", "Z")
    return {
        "resourceType": "Bundle",
        "id": _derived(visit, f"bundle/{stamp}"),
        "type": "collection",
        "timestamp": stamp,
        "entry": [{"fullUrl": _urn(r["id"]), "resource": r} for r in resources],
    }
