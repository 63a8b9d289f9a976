"""The bedside confirmation a robot sends with ``open_visit``: checked, then kept with the visit.

A wristband code (``method`` ``qr``) must name the booking's patient
(:func:`shared.protocol.wristband.names_patient`: the patient's ``urn:uuid:`` token or MRN)
or the visit is refused (``wrong-patient``, audited; no encounter). The encounter records
how (``qr``, ``screen``, ``none``), when (server clock) and who: the booking's nurse, the
one who escorts the robot (never an id the robot names).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from sqlalchemy.ext.asyncio import AsyncSession

from file_server.manifest import iso
from file_server.recorder import utc
from shared.db import Appointment, Encounter, Patient
from shared.protocol import control as msg
from shared.protocol.wristband import names_patient


async def wrong_patient(db: AsyncSession, appt: Appointment, bedside: msg.Bedside | None) -> bool:
    """Whether the confirmation's wristband code names someone else than the booking's
    patient (False when no code was read)."""
    if bedside is None or bedside.method != "qr" or bedside.code is None:
        return False
    patient = await db.get(Patient, appt.patient_id)
    return patient is None or not names_patient(bedside.code, appt.patient_id, patient.identifier)


def record(
    visit: Encounter,
    appt: Appointment,
    bedside: msg.Bedside | None,
    to_server: Callable[[float], float],
) -> None:
    """Keep the confirmation on the visit: the first one it gets (a resumed visit keeps
    what it was opened with); ``to_server`` maps robot clock to server clock."""
    if bedside is None or visit.bedside_method is not None:
        return
    visit.bedside_method = bedside.method
    if bedside.method != "none" and bedside.confirmed_at is not None:
        visit.bedside_confirmed_by = appt.nurse_id
        visit.bedside_confirmed_at = utc(to_server(bedside.confirmed_at))


def view(visit: Encounter) -> dict[str, Any] | None:
    """``{"method", "confirmed_by", "confirmed_at"}`` of a visit (None: not recorded)."""
    if visit.bedside_method is None:
        return None
    at = visit.bedside_confirmed_at
    return {
        "method": visit.bedside_method,
        "confirmed_by": visit.bedside_confirmed_by,
        "confirmed_at": None if at is None else iso(at),
    }
