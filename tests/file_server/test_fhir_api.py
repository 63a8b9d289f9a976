"""``GET /visits/{id}/fhir``: the visit as a FHIR R4 Bundle, validated with the
``fhir.resources`` package's R4B models (the R4 JSON schema from hl7.org is not reachable
here; Bundle, Encounter, Observation, Media and DocumentReference are the same in R4 and
R4B), UCUM units on every quantity, references resolved inside the bundle."""

from __future__ import annotations

import re
from typing import Any

import pytest
from sqlalchemy import select

from file_server.fhir import UCUM, visit_bundle
from shared.db import AuditEvent
from tests.file_server.test_records_api import N_FRAMES, STREAM, Server, coded, server

__all__ = ["coded", "server"]  # the stored visit's fixtures

fhir_r4b = pytest.importorskip("fhir.resources.R4B")


def _validate(bundle: dict[str, Any]) -> None:
    from fhir.resources.R4B.bundle import Bundle
    from fhir.resources.R4B.documentreference import DocumentReference
    from fhir.resources.R4B.encounter import Encounter
    from fhir.resources.R4B.media import Media
    from fhir.resources.R4B.observation import Observation

    Bundle.model_validate(bundle)  # the bundle itself, entries as generic resources
    models: dict[str, Any] = {"Encounter": Encounter, "Observation": Observation, "Media": Media,
              "DocumentReference": DocumentReference}  # fmt: skip
    for entry in bundle["entry"]:
        resource = entry["resource"]
        models[resource["resourceType"]].model_validate(resource)  # each one strictly
        # what the models leave out (R4's required bindings, ids, JSON rules), by hand
        assert resource["status"] in STATUS[resource["resourceType"]], resource["status"]
        assert ID.fullmatch(resource["id"]), resource["id"]
    _no_empty(bundle)


#: R4's required value sets of the status elements used.
STATUS = {
    "Encounter": {"planned", "arrived", "triaged", "in-progress", "onleave", "finished",
                  "cancelled", "entered-in-error", "unknown"},
    "Observation": {"registered", "preliminary", "final", "amended", "corrected",
                    "cancelled", "entered-in-error", "unknown"},
    "Media": {"preparation", "in-progress", "not-done", "on-hold", "stopped", "completed",
              "entered-in-error", "unknown"},
    "DocumentReference": {"current", "superseded", "entered-in-error"},
}  # fmt: skip
ID = re.compile(r"[A-Za-z0-9\-.]{1,64}")


def _no_empty(obj: Any) -> None:
    """FHIR JSON: no empty arrays, objects or strings, no nulls."""
    assert obj is not None and obj != "" and obj != [] and obj != {}
    if isinstance(obj, dict):
        for v in obj.values():
            _no_empty(v)
    elif isinstance(obj, list):
        for v in obj:
            _no_empty(v)


def _quantities(obj: Any) -> list[dict[str, Any]]:
    if isinstance(obj, dict):
        found = [obj["valueQuantity"]] if "valueQuantity" in obj else []
        return found + [q for v in obj.values() for q in _quantities(v)]
    if isinstance(obj, list):
        return [q for v in obj for q in _quantities(v)]
    return []


SQLITE = pytest.mark.parametrize("backend", ["sqlite"])


@SQLITE
async def test_visit_as_fhir_bundle(server: Server) -> None:
    s, v1 = server, server.world["v1"]
    r = await s.http.get(f"/visits/{v1}/fhir", headers=s.h("doc1"))
    assert r.status_code == 200, r.text
    assert r.headers["content-type"] == "application/fhir+json"
    bundle = r.json()
    _validate(bundle)
    assert bundle["resourceType"] == "Bundle" and bundle["type"] == "collection"
    kinds = [e["resource"]["resourceType"] for e in bundle["entry"]]
    assert kinds == ["Encounter", "Observation", "Observation", "Observation", "Media",
                     "DocumentReference"]  # fmt: skip
    urls = {e["fullUrl"] for e in bundle["entry"]}
    assert all(e["fullUrl"] == f"urn:uuid:{e['resource']['id']}" for e in bundle["entry"])
    enc = bundle["entry"][0]["resource"]
    assert enc["id"] == v1 and enc["status"] == "finished" and enc["class"]["code"] == "VR"
    assert enc["subject"]["reference"] == f"Patient/{s.world['p1']}"
    assert enc["subject"]["identifier"]["value"] == "MRN-p1"
    assert enc["period"] == {"start": "2027-03-01T09:00:00Z", "end": "2027-03-01T09:15:00Z"}
    for e in bundle["entry"][1:]:
        ref = e["resource"].get("encounter") or e["resource"]["context"]["encounter"][0]
        assert ref["reference"] in urls  # resolved inside the bundle
    quantities = _quantities(bundle)
    assert quantities and all(q["system"] == UCUM and q["code"] == q["unit"] for q in quantities)
    dist, wound, heart = (e["resource"] for e in bundle["entry"][1:4])
    assert dist["valueQuantity"]["value"] == 301.5 and dist["valueQuantity"]["code"] == "mm"
    assert [c["valueQuantity"]["value"] for c in dist["component"][:2]] == [300.9, 302.1]
    assert wound["valueQuantity"] == {"value": 412.0, "unit": "mm2", "system": UCUM,
                                      "code": "mm2"}  # fmt: skip
    grade = [c for c in wound["component"] if "valueInteger" in c]
    assert grade[0]["valueInteger"] == 1
    assert heart["code"]["coding"][0] == {"system": "http://loinc.org", "code": "8867-4",
                                          "display": "Heart rate"}  # fmt: skip
    assert heart["category"][0]["coding"][0]["code"] == "vital-signs"
    assert heart["valueQuantity"]["code"] == "/min" and heart["valueQuantity"]["value"] == 72.0
    media = bundle["entry"][4]["resource"]
    assert media["frames"] == N_FRAMES and media["deviceName"] == STREAM
    assert media["content"]["url"].endswith(f"/visits/{v1}/streams/{STREAM}/export.mp4")
    async with s.ctx.sessions() as db:
        rows = (await db.scalars(select(AuditEvent).where(AuditEvent.entity_type == "Media"))).all()
    (entry,) = [e for e in rows if (e.detail or {}).get("view") == "fhir"]
    assert str(entry.patient_id) == s.world["p1"] and (entry.detail or {})["entries"] == 6


def test_every_vital_and_an_empty_visit() -> None:
    view = {
        "visit": {"id": "0b6f0b8e-5d1e-4f61-9d8c-1d2f3a4b5c6d", "patient_id": "p",
                  "practitioner_id": "d", "nurse_id": "n", "status": "in-progress",
                  "period_start": "2027-03-01T09:00:00Z", "duration_s": None},
        "streams": [], "distance": [], "wound": [],
        "sensors": [{"measured_at": "2027-03-01T09:01:00Z", "code": c, "value": v, "unit": u,
                     "source": "sim"}
                    for c, v, u in (("heart-rate", 70, "/min"), ("spo2", 97, "%"),
                                    ("body-temp", 36.8, "Cel"), ("resp-rate", 14, "/min"))],
    }  # fmt: skip
    bundle = visit_bundle(view, "https://files.test")
    _validate(bundle)
    obs = [e["resource"] for e in bundle["entry"] if e["resource"]["resourceType"] == "Observation"]
    assert [o["code"]["coding"][0]["code"] for o in obs] == ["8867-4", "59408-5", "8310-5",
                                                             "resp-rate"]  # fmt: skip
    assert [o["valueQuantity"]["code"] for o in obs] == ["/min", "%", "Cel", "/min"]
    assert bundle["entry"][0]["resource"]["status"] == "in-progress"
    assert "end" not in bundle["entry"][0]["resource"]["period"]


@SQLITE
async def test_fhir_refusals(server: Server) -> None:
    s = server
    url = f"/visits/{s.world['v1']}/fhir"
    assert (await s.http.get(url)).status_code == 401
    for who, status in (("doc2", 404), ("nurse2", 404), ("admin", 403), ("robot1", 403)):
        r = await s.http.get(url, headers=s.h(who))
        assert r.status_code == status, (who, r.text)
