"""The records database: SQLAlchemy 2 models and the async engine factory.

Importing this package registers every table on :data:`Base.metadata` (Alembic's target).
"""

from shared.db.access import BreakGlassGrant, RefreshToken, SubjectKind
from shared.db.audit import AuditAction, AuditEvent, AuditOutcome
from shared.db.base import Base, utcnow
from shared.db.devices import Robot, RobotStatus
from shared.db.encounters import Encounter, EncounterStatus
from shared.db.media import (
    DistanceMeasurement,
    MediaFrame,
    MediaKind,
    MediaSegment,
    SensorReading,
    WoundMeasurement,
)
from shared.db.oncall import OnCallShift
from shared.db.people import AdministrativeGender, CareTeamMember, Patient, Role, User
from shared.db.radiology import RadiologyInstance
from shared.db.scheduling import RELEASED_STATUSES, Appointment, AppointmentStatus

__all__ = [
    "RELEASED_STATUSES",
    "AdministrativeGender",
    "Appointment",
    "AppointmentStatus",
    "AuditAction",
    "AuditEvent",
    "AuditOutcome",
    "Base",
    "BreakGlassGrant",
    "CareTeamMember",
    "DistanceMeasurement",
    "Encounter",
    "EncounterStatus",
    "MediaFrame",
    "MediaKind",
    "MediaSegment",
    "OnCallShift",
    "Patient",
    "RadiologyInstance",
    "RefreshToken",
    "Robot",
    "RobotStatus",
    "Role",
    "SensorReading",
    "SubjectKind",
    "User",
    "WoundMeasurement",
    "utcnow",
]
