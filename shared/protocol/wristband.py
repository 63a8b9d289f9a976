"""What a patient's wristband code says, sans-IO: the bedside check of the right patient.

The nurse shows the patient's wristband to one of the robot's cameras before capture; the
robot reads its QR code (:mod:`robot_client.bedside`, OpenCV) and checks that it names the
booking's patient. A code's text is one of two forms:

``urn:uuid:<patient id>`` (or the bare UUID)
    The telemed token: the patient's id in the records (``telemed admin patient add``
    prints it). It holds no medical record number, and the robot checks it itself (the
    booking names the patient's id), offline too.
anything else
    The hospital's medical record number as the wristband prints it (the patient's
    ``identifier``), optionally written ``MRN:<number>``. The robot does not hold MRNs: it
    sends the code with ``open_visit`` and the file server checks it against the booking's
    patient before the encounter is created.

A code is at most :data:`MAX_CODE` characters of printable text; leading and trailing
white space is ignored. Codes are PHI: they travel over the TLS control channel, never
into logs.
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass
from typing import Literal

#: Longest wristband code accepted (characters).
MAX_CODE = 256
URN_PREFIX = "urn:uuid:"
MRN_PREFIX = "MRN:"

CodeKind = Literal["patient-id", "mrn"]
Verdict = Literal["match", "mismatch", "server"]


class WristbandError(ValueError):
    """A code that is not a patient code (empty, too long, control characters)."""


@dataclass(frozen=True, slots=True)
class WristbandCode:
    """A parsed wristband code.

    Attributes
    ----------
    kind : {"patient-id", "mrn"}
    value : str
        The patient id (canonical lower-case UUID) or the MRN.
    """

    kind: CodeKind
    value: str


def parse_code(text: str) -> WristbandCode:
    """The patient a wristband code names.

    Parameters
    ----------
    text : str
        The decoded QR text.

    Returns
    -------
    WristbandCode

    Raises
    ------
    WristbandError
        Empty, longer than :data:`MAX_CODE`, or holding control characters.
    """
    code = text.strip()
    if not code:
        raise WristbandError("the wristband code is empty")
    if len(code) > MAX_CODE:
        raise WristbandError(f"the wristband code is longer than {MAX_CODE} characters")
    if not code.isprintable():
        raise WristbandError("the wristband code holds control characters")
    urn = code.lower().startswith(URN_PREFIX)
    try:
        return WristbandCode("patient-id", str(uuid.UUID(code[len(URN_PREFIX) :] if urn else code)))
    except ValueError:
        if urn:
            raise WristbandError("the wristband code's urn:uuid: holds no UUID") from None
    if code.upper().startswith(MRN_PREFIX):
        code = code[len(MRN_PREFIX) :].strip()
        if not code:
            raise WristbandError("the wristband code's MRN: is empty")
    return WristbandCode("mrn", code)


def token_for(patient_id: str | uuid.UUID) -> str:
    """The telemed wristband token of a patient (``urn:uuid:<id>``)."""
    return URN_PREFIX + str(uuid.UUID(str(patient_id)))


def local_verdict(code: WristbandCode, patient_id: str) -> Verdict:
    """What the robot can tell from the booking alone: ``match`` / ``mismatch`` for a
    patient-id code, ``server`` for an MRN (only the records know the patient's MRN)."""
    if code.kind == "mrn":
        return "server"
    return "match" if code.value == str(uuid.UUID(str(patient_id))) else "mismatch"


def names_patient(text: str, patient_id: str | uuid.UUID, identifier: str) -> bool:
    """Whether a wristband code names this patient (the file server's check).

    Parameters
    ----------
    text : str
        The code as read.
    patient_id : str or UUID
        The booking's patient.
    identifier : str
        That patient's MRN.

    Returns
    -------
    bool
        False too for a code that is not a patient code.
    """
    try:
        code = parse_code(text)
    except WristbandError:
        return False
    if code.kind == "patient-id":
        return code.value == str(uuid.UUID(str(patient_id)))
    return code.value == identifier.strip()
