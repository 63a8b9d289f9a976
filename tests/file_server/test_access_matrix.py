"""Every file server endpoint x every caller gives the expected status; nothing answers
anonymously or to a bad token. A new endpoint fails :func:`test_every_route_is_in_the_matrix`
until it is added here (and so to the rules), as the admin service's matrix does.

Callers: doc1 (treats p1, v1's physician), doc2 (another physician's patient), nurse1
(escorts v1), nurse2 (does not), admin (manages, never views clinical media), robot1
(v1's robot, which uploads but never reads). A visit no one may see is 404; a role that
may never is 403.
"""

from __future__ import annotations

import re
import uuid
from dataclasses import dataclass

import pytest

from tests.admin.test_auth_matrix import bad_tokens
from tests.file_server.test_records_api import FIRST_INDEX, STREAM, Server, coded, server

__all__ = ["coded", "server"]  # the stored visit's fixtures

pytestmark = pytest.mark.parametrize("backend", ["sqlite"])

PUBLIC = {("GET", "/health"), ("GET", "/auth/config"), ("GET", "/metrics")}
CALLERS = ("doc1", "doc2", "nurse1", "nurse2", "admin", "robot1")
#: Clinical reads: the care team (doc1) and the escorting nurse (nurse1) only.
READ = {"doc1": 200, "nurse1": 200, "doc2": 404, "nurse2": 404, "admin": 403, "robot1": 403}


@dataclass
class Case:
    method: str
    route: str
    expected: dict[str, int]
    body: bytes | None = None
    query: str = ""

    def path(self, s: Server) -> str:
        path = self.route.format(
            v1=s.world["v1"], p1=s.world["p1"], stream=STREAM, k=FIRST_INDEX, seq=1,
            uid="1.2.3.4",
        )  # fmt: skip
        return path + self.query


CASES = [
    Case("GET", "/visits/{v1}", READ),
    Case("GET", "/visits/{v1}/manifest", READ),
    Case("GET", "/visits/{v1}/compare", READ),
    Case("GET", "/visits/{v1}/fhir", READ),
    Case("GET", "/visits/{v1}/streams/{stream}/frames/{k}", READ),
    Case("GET", "/visits/{v1}/streams/{stream}/frames", READ, query="?at=2027-03-01T09:00:01Z"),
    Case("GET", "/visits/{v1}/streams/{stream}/frames/{k}/roi.png", READ),
    Case("GET", "/visits/{v1}/streams/{stream}/units/{k}", READ),
    Case("GET", "/visits/{v1}/streams/{stream}/units", READ),
    Case("GET", "/visits/{v1}/streams/{stream}/segments", READ),
    Case("GET", "/visits/{v1}/streams/{stream}/segments/{seq}", READ),
    Case("GET", "/visits/{v1}/streams/{stream}/export.mp4", READ),
    # requests to the robot are the physician's; v1's robot is not connected: 409
    Case(
        "POST",
        "/visits/{v1}/requests",
        {**READ, "doc1": 409, "nurse1": 403, "nurse2": 403},
        body=b'{"what": "key_frame", "stream": "camera-2"}',
    ),  # fmt: skip
    # a patient's wound progress: the care team; another physician's or nurse's patient 403
    Case("GET", "/patients/{p1}/wound-progress", {**READ, "doc2": 403, "nurse2": 403}),
    # store and forward: each clinician sees the visits they may see (doc2: none of p1's)
    Case("GET", "/stored-visits", {**READ, "doc2": 200, "nurse2": 200}, query="?wait=0"),
    # uploads are robots' only, for a visit they opened on the control channel
    Case(
        "POST",
        "/ingest/visits/{v1}/streams/{stream}/units",
        {**dict.fromkeys(CALLERS, 403), "robot1": 404},
        body=b"",
    ),  # fmt: skip
    # a frame as DICOM: a records read
    Case("GET", "/visits/{v1}/streams/{stream}/frames/{k}.dcm", READ),
    Case("GET", "/visits/{v1}/streams/{stream}/export.dcm", READ),
    # a patient's radiology: the care team (an empty body is not DICOM: 415; no stored
    # instance 1.2.3.4: 404); another physician's or nurse's patient 403
    Case(
        "POST",
        "/patients/{p1}/radiology",
        {**READ, "doc1": 415, "nurse1": 415, "doc2": 403, "nurse2": 403},
        body=b"",
    ),  # fmt: skip
    Case("GET", "/patients/{p1}/radiology", {**READ, "doc2": 403, "nurse2": 403}),
    Case(
        "GET",
        "/patients/{p1}/radiology/{uid}",
        {**READ, "doc1": 404, "nurse1": 404, "doc2": 403, "nurse2": 403},
    ),  # fmt: skip
    # STOW-RS: any clinician may post; each file reaches only the caller's patients (the
    # matrix's body is not multipart/related: 415)
    Case(
        "POST", "/studies", {**dict.fromkeys(CALLERS, 415), "admin": 403, "robot1": 403}, body=b""
    ),  # fmt: skip
    # QIDO-RS: a search over the caller's patients (nothing stored: 204, no match, to every
    # clinician); WADO-RS of UIDs no stored instance has: 404
    *(
        Case("GET", route, {**dict.fromkeys(CALLERS, 204), "admin": 403, "robot1": 403})
        for route in (
            "/studies",
            "/studies/{uid}/series",
            "/studies/{uid}/instances",
            "/studies/{uid}/series/{uid}/instances",
        )
    ),  # fmt: skip
    *(
        Case("GET", route, {**dict.fromkeys(CALLERS, 404), "admin": 403, "robot1": 403})
        for route in (
            "/studies/{uid}",
            "/studies/{uid}/series/{uid}",
            "/studies/{uid}/series/{uid}/instances/{uid}",
            "/studies/{uid}/metadata",
            "/studies/{uid}/series/{uid}/metadata",
            "/studies/{uid}/series/{uid}/instances/{uid}/metadata",
            "/studies/{uid}/series/{uid}/instances/{uid}/frames/{k}",
        )
    ),  # fmt: skip
]


def _generic(path: str) -> str:
    return re.sub(r"\{[^}]+\}", "{}", path)


async def test_every_route_is_in_the_matrix(server: Server) -> None:
    schema = (await server.http.get("/openapi.json")).json()
    ops = {(m.upper(), _generic(p)) for p, item in schema["paths"].items() for m in item}
    assert ops - PUBLIC == {(c.method, _generic(c.route)) for c in CASES}


async def test_matrix(server: Server) -> None:
    s = server
    failures = []
    for case in CASES:
        for caller, headers in bad_tokens(s.ctx.keys).items():
            r = await s.http.request(case.method, case.path(s), headers=headers, content=case.body)
            if r.status_code != 401 or r.headers["content-type"] != "application/problem+json":
                failures.append(f"{caller} {case.method} {case.route}: {r.status_code}")
        for caller in CALLERS:
            headers = {**s.h(caller), "Content-Type": "application/json"}
            r = await s.http.request(case.method, case.path(s), headers=headers, content=case.body)
            want = case.expected[caller]
            if r.status_code != want:
                failures.append(f"{caller} {case.method} {case.route}: {r.status_code} "
                                f"(want {want}) {r.text[:120]}")  # fmt: skip
            elif want >= 400 and r.headers["content-type"] != "application/problem+json":
                failures.append(f"{caller} {case.method} {case.route}: not problem JSON")
    assert not failures, "\n".join(failures)


async def test_another_visit_is_404_to_all(server: Server) -> None:
    s = server
    for case in CASES[:12]:
        path = case.route.format(v1=uuid.uuid4(), stream=STREAM, k=FIRST_INDEX, seq=1)
        path += case.query
        r = await s.http.get(path, headers=s.h("doc1"))
        assert r.status_code == 404, (case.route, r.text)
