"""Media and measurement records of a visit, filled by the file server and the robot.

FHIR neighbours: a stored segment is a ``Media`` / ``DocumentReference``; measurements and
sensor readings are ``Observation``s (values with UCUM units).
"""

from __future__ import annotations

import enum
import uuid
from datetime import datetime
from typing import Any

from sqlalchemy import JSON, BigInteger, ForeignKey, Index, Integer, String, UniqueConstraint
from sqlalchemy.orm import Mapped, mapped_column

from shared.db.base import Base, IdMixin, enum_type, utcnow


class MediaKind(enum.StrEnum):
    """What a stored segment carries."""

    video = "video"
    audio = "audio"
    sensor = "sensor"


class MediaSegment(IdMixin, Base):
    """A stored piece of one stream of a visit (one camera, the audio, or sensor data).

    ``storage_key`` names the object in the blob store (local RAID volume or S3), which holds
    it encrypted; ``sha256`` is over the plaintext so integrity can be checked end to end.
    """

    __tablename__ = "media_segment"
    __table_args__ = (UniqueConstraint("encounter_id", "stream", "sequence"),)

    encounter_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("encounter.id"), index=True)
    kind: Mapped[MediaKind] = mapped_column(enum_type(MediaKind))
    stream: Mapped[str] = mapped_column(String(32), comment="e.g. camera-0, audio, ppn")
    sequence: Mapped[int] = mapped_column(comment="segment number within the stream")
    codec: Mapped[str] = mapped_column(String(32))
    container: Mapped[str | None] = mapped_column(String(16))
    starts_at: Mapped[datetime]
    ends_at: Mapped[datetime | None]
    storage_key: Mapped[str] = mapped_column(String(512), unique=True)
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class MediaFrame(Base):
    """Index of one frame in a segment (for seeking and the previous-visit comparison).

    A frame is stored once per stream of a visit (``encounter_id``, ``stream``,
    ``frame_index``): a unit the robot sends again after a reconnect is recognised by its
    index and SHA-256 (over the access unit exactly as the robot's encoder produced it).
    """

    __tablename__ = "media_frame"
    __table_args__ = (
        UniqueConstraint("segment_id", "frame_index"),
        UniqueConstraint("encounter_id", "stream", "frame_index"),
    )

    id: Mapped[int] = mapped_column(
        BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True
    )
    segment_id: Mapped[uuid.UUID] = mapped_column(
        ForeignKey("media_segment.id", ondelete="CASCADE"), index=True
    )
    encounter_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("encounter.id"), index=True)
    stream: Mapped[str] = mapped_column(String(32), comment="camera-1 .. camera-4, audio, sensors")
    frame_index: Mapped[int] = mapped_column(comment="source frame index")
    captured_at: Mapped[datetime] = mapped_column(comment="robot capture time, server clock")
    sha256: Mapped[str] = mapped_column(String(64), comment="of the access unit")
    live: Mapped[bool] = mapped_column(
        default=True, comment="arrived over RTP in time (else uploaded from the robot's spool)"
    )
    rtp_timestamp: Mapped[int | None] = mapped_column(BigInteger, comment="90 kHz clock")
    byte_offset: Mapped[int] = mapped_column(BigInteger)
    size_bytes: Mapped[int]
    is_keyframe: Mapped[bool] = mapped_column(default=False)
    roi: Mapped[dict[str, Any] | None] = mapped_column(JSON, comment="ROI polygon, pixels")


class DistanceMeasurement(IdMixin, Base):
    """Laser distance from the four cameras (seed 3.3) with its tolerance interval, in mm."""

    __tablename__ = "distance_measurement"

    encounter_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("encounter.id"), index=True)
    measured_at: Mapped[datetime]
    distance_mm: Mapped[float]
    interval_low_mm: Mapped[float | None]
    interval_high_mm: Mapped[float | None]
    confidence: Mapped[float | None] = mapped_column(comment="fraction, e.g. 0.99")
    method: Mapped[str] = mapped_column(String(32))
    per_camera_mm: Mapped[list[float] | None] = mapped_column(JSON)
    estimator: Mapped[str | None] = mapped_column(
        String(32), comment="law-of-sines, closest-approach or least-squares"
    )
    spread_mm: Mapped[float | None] = mapped_column(
        comment="largest difference between the estimators, mm"
    )


class WoundMeasurement(IdMixin, Base):
    """Wound size, colour and tissue composition at one visit (mm, mm^2, fractions)."""

    __tablename__ = "wound_measurement"

    encounter_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("encounter.id"), index=True)
    measured_at: Mapped[datetime]
    area_mm2: Mapped[float]
    projected_area_mm2: Mapped[float | None]
    length_mm: Mapped[float | None]
    width_mm: Mapped[float | None]
    perimeter_mm: Mapped[float | None]
    redness: Mapped[float | None] = mapped_column(comment="mean CIELAB a* of the wound bed")
    infection_grade: Mapped[int | None]
    tissue_fractions: Mapped[dict[str, float] | None] = mapped_column(JSON)
    periwound_delta_a: Mapped[float | None] = mapped_column(
        comment="periwound erythema: ring a* minus far-skin a* (CIELAB)"
    )
    infected_regions: Mapped[list[dict[str, Any]] | None] = mapped_column(
        JSON, comment="graded red regions around the wound"
    )
    mask_storage_key: Mapped[str | None] = mapped_column(String(512))
    method: Mapped[str] = mapped_column(String(64))
    drawn_by_id: Mapped[uuid.UUID | None] = mapped_column(
        ForeignKey("user_account.id"), comment="physician who redrew the ROI, if any"
    )
    prediction: Mapped[dict[str, Any] | None] = mapped_column(
        JSON, comment="healing fit from the visits up to this one"
    )


class SensorReading(Base):
    """A patient-network (Bluetooth GATT) sensor value, e.g. heart rate in /min."""

    __tablename__ = "sensor_reading"
    __table_args__ = (Index("ix_sensor_reading_patient_time", "patient_id", "measured_at"),)

    id: Mapped[int] = mapped_column(
        BigInteger().with_variant(Integer, "sqlite"), primary_key=True, autoincrement=True
    )
    patient_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("patient.id"))
    encounter_id: Mapped[uuid.UUID | None] = mapped_column(ForeignKey("encounter.id"), index=True)
    measured_at: Mapped[datetime]
    code: Mapped[str] = mapped_column(String(32), comment="e.g. heart-rate, spo2, body-temp")
    value: Mapped[float]
    unit: Mapped[str] = mapped_column(String(16), comment="UCUM, e.g. /min, %, Cel")
    source: Mapped[str | None] = mapped_column(String(64), comment="GATT device address")
