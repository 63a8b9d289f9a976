"""Wristband codes: the two forms, refusals, the robot's and the server's checks."""

from __future__ import annotations

import json
import uuid

import pytest

from shared.protocol import control as msg
from shared.protocol.wristband import (
    MAX_CODE,
    WristbandCode,
    WristbandError,
    local_verdict,
    names_patient,
    parse_code,
    token_for,
)

PATIENT = "0b1e4c1e-3f0a-4c55-9a1c-2d7d9b1f6a10"


def test_patient_id_forms() -> None:
    want = WristbandCode("patient-id", PATIENT)
    assert parse_code(f"urn:uuid:{PATIENT}") == want
    assert parse_code(f"  URN:UUID:{PATIENT.upper()}\n") == want
    assert parse_code(PATIENT) == want
    assert parse_code(token_for(uuid.UUID(PATIENT))) == want
    assert token_for(PATIENT) == f"urn:uuid:{PATIENT}"


def test_mrn_forms() -> None:
    assert parse_code("MRN-1001") == WristbandCode("mrn", "MRN-1001")
    assert parse_code("MRN:000123") == WristbandCode("mrn", "000123")
    assert parse_code(" mrn: 000123 ") == WristbandCode("mrn", "000123")


@pytest.mark.parametrize(
    "text", ["", "   ", "MRN:", "urn:uuid:not-a-uuid", "x" * (MAX_CODE + 1), "MRN\x00-1", "a\tb"]
)
def test_refused(text: str) -> None:
    with pytest.raises(WristbandError):
        parse_code(text)


def test_robot_verdict() -> None:
    assert local_verdict(parse_code(token_for(PATIENT)), PATIENT) == "match"
    assert local_verdict(parse_code(token_for(uuid.uuid4())), PATIENT) == "mismatch"
    assert local_verdict(parse_code("MRN-1001"), PATIENT) == "server"


def test_server_check() -> None:
    assert names_patient(token_for(PATIENT), PATIENT, "MRN-1001")
    assert names_patient("MRN-1001", uuid.UUID(PATIENT), "MRN-1001")
    assert names_patient("MRN:MRN-1001", PATIENT, "MRN-1001")
    assert not names_patient("MRN-1002", PATIENT, "MRN-1001")
    assert not names_patient(token_for(uuid.uuid4()), PATIENT, "MRN-1001")
    assert not names_patient("", PATIENT, "MRN-1001")
    assert not names_patient("mrn-1001", PATIENT, "MRN-1001")  # exact, as printed


def test_open_visit_bedside_field() -> None:
    base = {"type": "open_visit", "id": 1, "appointment_id": PATIENT, "started_at": 1.0}
    plain = msg.parse_robot_message(msg.encode(msg.OpenVisit(**base)))
    assert plain.bedside is None
    qr = msg.OpenVisit(**base, bedside={"method": "qr", "code": "MRN-1", "confirmed_at": 2.0})
    back = msg.parse_robot_message(msg.encode(qr))
    assert back.bedside == msg.Bedside(method="qr", code="MRN-1", confirmed_at=2.0)
    none = msg.OpenVisit(**base, bedside={"method": "none"})
    assert msg.parse_robot_message(msg.encode(none)).bedside.method == "none"
    for bad in (
        {"method": "qr", "confirmed_at": 2.0},  # no code
        {"method": "screen", "code": "MRN-1", "confirmed_at": 2.0},  # a code without qr
        {"method": "screen"},  # confirmed, but when?
        {"method": "none", "confirmed_at": 2.0},
        {"method": "retina", "confirmed_at": 2.0},
        {"method": "qr", "code": "x" * 257, "confirmed_at": 2.0},
    ):
        text = json.dumps({**base, "bedside": bad})
        with pytest.raises(msg.ControlError) as err:
            msg.parse_robot_message(text)
        assert err.value.code == "invalid"
