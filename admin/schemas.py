"""Request and response bodies of the admin API (separate Create / Update / Public shapes).

Times are RFC 3339 with an offset (naive times are refused) and are returned in UTC.
"""

from __future__ import annotations

import re
import uuid
from datetime import date, datetime
from typing import Annotated, Any, Generic, TypeVar

from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    StrictBool,
    StringConstraints,
    model_validator,
)

from shared.db import (
    AdministrativeGender,
    AppointmentStatus,
    EncounterStatus,
    RobotStatus,
    Role,
)
from shared.records.bodies import Instant as Instant
from shared.records.bodies import Strict
from shared.security.passwords import MIN_PASSWORD_LENGTH

T = TypeVar("T")

Name = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=200)]
Place = Annotated[str, StringConstraints(strip_whitespace=True, min_length=1, max_length=100)]
Username = Annotated[
    str, StringConstraints(strip_whitespace=True, pattern=r"^[a-z0-9][a-z0-9._-]{1,63}$")
]
Identifier = Annotated[
    str, StringConstraints(strip_whitespace=True, pattern=r"^[A-Za-z0-9][A-Za-z0-9._/-]{0,63}$")
]
Password = Annotated[str, StringConstraints(min_length=MIN_PASSWORD_LENGTH, max_length=256)]
Text = Annotated[str, StringConstraints(max_length=10_000)]
Reason = Annotated[str, StringConstraints(strip_whitespace=True, min_length=10, max_length=2000)]


def _not_future(value: date) -> date:
    if value > date.today():
        raise ValueError("birth date is in the future")
    if value.year < 1850:
        raise ValueError("birth date is before 1850")
    return value


def _iso_date_only(value: object) -> object:
    if isinstance(value, date) or (isinstance(value, str) and _ISO_DATE.match(value)):
        return value
    raise ValueError("expected a date as YYYY-MM-DD")


_ISO_DATE = re.compile(r"^\d{4}-\d{2}-\d{2}$")
BirthDate = Annotated[date, BeforeValidator(_iso_date_only), AfterValidator(_not_future)]


class Public(BaseModel):
    model_config = ConfigDict(from_attributes=True)


class Page(BaseModel, Generic[T]):
    """One page of a listing."""

    items: list[T]
    total: int = Field(description="matching records in all pages")
    limit: int
    offset: int


# --- sign-in ---------------------------------------------------------------------------------


class TokenPair(BaseModel):
    """OAuth2 token response (RFC 6749 section 5.1)."""

    access_token: str
    token_type: str = "bearer"  # noqa: S105
    expires_in: int = Field(description="seconds")
    refresh_token: str
    refresh_expires_in: int = Field(description="seconds of idle time before automatic logoff")


class RefreshRequest(Strict):
    refresh_token: Annotated[str, StringConstraints(min_length=1, max_length=200)]


class Me(BaseModel):
    kind: str
    id: uuid.UUID
    role: str


# --- users -----------------------------------------------------------------------------------


class UserCreate(Strict):
    username: Username
    display_name: Name
    role: Role
    password: Password


class UserUpdate(Strict):
    display_name: Name | None = None
    role: Role | None = None
    password: Password | None = None
    active: StrictBool | None = None


class UserPublic(Public):
    id: uuid.UUID
    username: str
    display_name: str
    role: Role
    active: bool
    created_at: datetime
    updated_at: datetime


# --- robots ----------------------------------------------------------------------------------


class RobotCreate(Strict):
    serial_number: Identifier
    display_name: Name
    location: Name | None = None


class RobotUpdate(Strict):
    display_name: Name | None = None
    location: Name | None = None
    status: RobotStatus | None = None
    active: StrictBool | None = None


class RobotPublic(Public):
    id: uuid.UUID
    serial_number: str
    display_name: str
    location: str | None
    status: RobotStatus
    active: bool
    credentials_rotated_at: datetime | None
    created_at: datetime
    updated_at: datetime


class RobotCredentials(BaseModel):
    """Shown once, at enrolment or rotation: store them on the robot, nowhere else."""

    robot: RobotPublic
    client_id: str = Field(description="the serial number, for grant_type=client_credentials")
    client_secret: str
    device_key_hex: str = Field(description="32-byte pre-shared device key (media keys derive)")


# --- patients --------------------------------------------------------------------------------


class PatientCreate(Strict):
    identifier: Identifier = Field(description="the hospital's medical record number")
    family_name: Name
    given_name: Name
    birth_date: BirthDate | None = None
    gender: AdministrativeGender = AdministrativeGender.unknown
    ward: Place | None = None


class PatientUpdate(Strict):
    family_name: Name | None = None
    given_name: Name | None = None
    birth_date: BirthDate | None = None
    gender: AdministrativeGender | None = None
    ward: Place | None = None
    active: StrictBool | None = None


class PatientPublic(Public):
    id: uuid.UUID
    identifier: str
    family_name: str
    given_name: str
    birth_date: date | None
    gender: AdministrativeGender
    ward: str | None
    active: bool
    unknown: bool = Field(description="registered unidentified at an unscheduled encounter")
    merged_into_id: uuid.UUID | None = Field(
        description="a tombstone: the record this unknown patient was merged into"
    )
    merged_at: datetime | None
    created_at: datetime
    updated_at: datetime


class PatientMerge(Strict):
    target_id: uuid.UUID = Field(description="the identified patient's record")


class PatientMerged(BaseModel):
    """What a merge moved from the unknown record (now a tombstone) to the target."""

    patient: PatientPublic = Field(description="the target record")
    merged_from: uuid.UUID
    moved: dict[str, int] = Field(description="rows moved, by table")


class CareTeamAssign(Strict):
    practitioner_id: uuid.UUID


class CareTeamPublic(Public):
    patient_id: uuid.UUID
    practitioner_id: uuid.UUID
    assigned_at: datetime


class BreakGlassRequest(Strict):
    reason: Reason


class BreakGlassPublic(Public):
    id: uuid.UUID
    user_id: uuid.UUID
    patient_id: uuid.UUID
    reason: str
    granted_at: datetime
    expires_at: datetime


# --- appointments ----------------------------------------------------------------------------


class _Period(Strict):
    @model_validator(mode="after")
    def _ordered(self) -> _Period:
        start = getattr(self, "starts_at", None)
        end = getattr(self, "ends_at", None)
        if start is not None and end is not None and end <= start:
            raise ValueError("ends_at must be after starts_at")
        return self


class AppointmentCreate(_Period):
    robot_id: uuid.UUID
    patient_id: uuid.UUID
    practitioner_id: uuid.UUID
    nurse_id: uuid.UUID
    starts_at: Instant
    ends_at: Instant
    description: Annotated[str, StringConstraints(max_length=500)] | None = None


class AppointmentUpdate(_Period):
    robot_id: uuid.UUID | None = None
    practitioner_id: uuid.UUID | None = None
    nurse_id: uuid.UUID | None = None
    starts_at: Instant | None = None
    ends_at: Instant | None = None
    status: AppointmentStatus | None = None
    description: Annotated[str, StringConstraints(max_length=500)] | None = None
    cancellation_reason: Text | None = None


class AppointmentPublic(Public):
    id: uuid.UUID
    robot_id: uuid.UUID
    patient_id: uuid.UUID
    practitioner_id: uuid.UUID
    nurse_id: uuid.UUID
    starts_at: datetime
    ends_at: datetime
    status: AppointmentStatus
    description: str | None
    cancellation_reason: str | None
    created_at: datetime
    updated_at: datetime


class BookingWarning(BaseModel):
    """A soft conflict: the physician or nurse is already booked then."""

    code: str = Field(description="physician_double_booked or nurse_double_booked")
    message: str
    conflicting_appointment_id: uuid.UUID


class AppointmentBooked(AppointmentPublic):
    warnings: list[BookingWarning] = []


# --- the on-call roster and unscheduled encounters -------------------------------------------


class OnCallCreate(_Period):
    user_id: uuid.UUID = Field(description="a physician or a nurse")
    starts_at: Instant
    ends_at: Instant


class OnCallPublic(Public):
    id: uuid.UUID
    user_id: uuid.UUID
    role: Role | None = Field(default=None, description="the user's role")
    starts_at: datetime
    ends_at: datetime
    created_by_id: uuid.UUID | None
    created_at: datetime


class UnscheduledCreate(Strict):
    patient_identifier: Identifier | None = Field(
        default=None,
        description="the patient's MRN, if identified on the spot (absent: registered unknown)",
    )
    minutes: Annotated[int, Field(ge=5, le=480)] = Field(
        default=60, description="how long the booking holds the robot"
    )


class UnscheduledOpened(AppointmentPublic):
    """The booking opened for the on-call physician, in the agenda's shape."""

    patient_identifier: str = Field(description="the MRN given, or the unknown-... one made")
    patient_unknown: bool


# --- visits ----------------------------------------------------------------------------------


class VisitCreate(Strict):
    appointment_id: uuid.UUID | None = None
    robot_id: uuid.UUID
    patient_id: uuid.UUID
    practitioner_id: uuid.UUID
    nurse_id: uuid.UUID
    period_start: Instant
    duration_s: Annotated[float, Field(ge=0, le=7 * 24 * 3600)] | None = None
    status: EncounterStatus = EncounterStatus.planned


class VisitUpdate(Strict):
    status: EncounterStatus | None = None
    period_start: Instant | None = None
    duration_s: Annotated[float, Field(ge=0, le=7 * 24 * 3600)] | None = None
    comments: Text | None = Field(
        default=None,
        description="physicians only: a new version of the comments (the history keeps "
        "every version; null is refused)",
    )


class VisitCommentCreate(Strict):
    body: Text = Field(description="the new version of the visit's comments")


class VisitCommentPublic(Public):
    id: uuid.UUID
    encounter_id: uuid.UUID
    version: int = Field(description="1, 2, ... per visit; the highest is the visit's comments")
    author_id: uuid.UUID
    written_at: datetime
    body: str
    break_glass: bool = Field(description="written under an emergency grant")


class VisitPublic(Public):
    id: uuid.UUID
    appointment_id: uuid.UUID | None
    robot_id: uuid.UUID
    patient_id: uuid.UUID
    practitioner_id: uuid.UUID
    nurse_id: uuid.UUID
    status: EncounterStatus
    period_start: datetime
    duration_s: float | None
    comments: str | None = Field(description="null unless the caller is a treating physician")
    created_at: datetime
    updated_at: datetime


# --- wound measurements -----------------------------------------------------------------------


class WoundMeasurementPublic(Public):
    id: uuid.UUID
    encounter_id: uuid.UUID
    measured_at: datetime
    area_mm2: float
    projected_area_mm2: float | None
    length_mm: float | None
    width_mm: float | None
    perimeter_mm: float | None
    redness: float | None
    periwound_delta_a: float | None
    infection_grade: int | None
    tissue_fractions: dict[str, float] | None
    infected_regions: list[dict[str, Any]] | None
    method: str
    prediction: dict[str, Any] | None = None


class DistanceMeasurementPublic(Public):
    """A stored laser distance (mm) with its interval, estimator and consistency spread."""

    id: uuid.UUID
    encounter_id: uuid.UUID
    measured_at: datetime
    distance_mm: float
    interval_low_mm: float | None
    interval_high_mm: float | None
    confidence: float | None
    method: str
    per_camera_mm: list[float] | None
    estimator: str | None
    spread_mm: float | None


# --- audit -----------------------------------------------------------------------------------


class AuditEventPublic(Public):
    seq: int
    recorded_at: datetime
    actor_kind: str
    actor_id: uuid.UUID | None
    actor_role: str | None
    action: str
    entity_type: str
    entity_id: str | None
    patient_id: uuid.UUID | None
    outcome: str
    break_glass: bool
    reason: str | None
    request_id: str | None
    source_ip: str | None
