"""A patient's radiology studies: DICOM Part-10 instances imported into the file server.

One row per stored SOP instance (FHIR neighbour: ``ImagingStudy`` / its ``instance``). The
file itself is kept, byte for byte as uploaded, sealed in the blob store under
``storage_key`` (as the visits' segments are); ``sha256`` is over the plaintext file. The
DICOM identifiers are copied from the file for searching (QIDO-RS-like) by study and series;
``PatientID`` is not: the file was refused unless it equals the patient's MRN.
"""

from __future__ import annotations

import uuid
from datetime import datetime

from sqlalchemy import BigInteger, ForeignKey, Index, String
from sqlalchemy.orm import Mapped, mapped_column

from shared.db.base import Base, IdMixin, utcnow


class RadiologyInstance(IdMixin, Base):
    """One imported DICOM instance of a patient (a file of a series of a study)."""

    __tablename__ = "radiology_instance"
    __table_args__ = (Index("ix_radiology_instance_patient_study", "patient_id", "study_uid"),)

    patient_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("patient.id"))
    study_uid: Mapped[str] = mapped_column(String(64), comment="StudyInstanceUID (0020,000D)")
    series_uid: Mapped[str] = mapped_column(String(64), comment="SeriesInstanceUID (0020,000E)")
    sop_uid: Mapped[str] = mapped_column(
        String(64), unique=True, comment="SOPInstanceUID (0008,0018)"
    )
    sop_class_uid: Mapped[str] = mapped_column(String(64), comment="SOPClassUID (0008,0016)")
    transfer_syntax_uid: Mapped[str] = mapped_column(String(64), comment="(0002,0010)")
    modality: Mapped[str | None] = mapped_column(String(16), comment="e.g. CR, CT, MR, US")
    study_date: Mapped[str | None] = mapped_column(String(8), comment="StudyDate, YYYYMMDD")
    study_description: Mapped[str | None] = mapped_column(String(64))
    series_number: Mapped[int | None]
    instance_number: Mapped[int | None]
    storage_key: Mapped[str] = mapped_column(String(512), unique=True)
    size_bytes: Mapped[int] = mapped_column(BigInteger)
    sha256: Mapped[str] = mapped_column(String(64), comment="of the file as uploaded")
    uploaded_by_id: Mapped[uuid.UUID] = mapped_column(ForeignKey("user_account.id"))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
