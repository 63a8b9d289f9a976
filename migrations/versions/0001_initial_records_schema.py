"""initial records schema

Revision ID: 0001
Revises:
Create Date: 2026-12-14

Hand-written after autogenerate: the booking overlap rule (PostgreSQL exclusion
constraint with btree_gist; SQLite triggers) and the append-only audit table triggers.
"""

from __future__ import annotations

from collections.abc import Sequence

import sqlalchemy as sa
from alembic import op

revision: str = "0001"
down_revision: str | None = None
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None


#: Appointments in these statuses no longer hold the robot (shared.db.scheduling).
HOLDS_ROBOT = "status NOT IN ('cancelled', 'noshow')"
OVERLAP_MESSAGE = "appointment overlaps another booking of the same robot"
APPEND_ONLY_MESSAGE = "audit_event is append-only"


def _overlap_exists(exclude_self: bool) -> str:
    self_clause = " AND a.id != NEW.id" if exclude_self else ""
    return (
        "EXISTS (SELECT 1 FROM appointment a WHERE a.robot_id = NEW.robot_id"
        f" AND a.{HOLDS_ROBOT} AND a.starts_at < NEW.ends_at AND NEW.starts_at < a.ends_at"
        f"{self_clause})"
    )


def _upgrade_postgresql() -> None:
    op.execute("CREATE EXTENSION IF NOT EXISTS btree_gist")
    op.execute(
        "ALTER TABLE appointment ADD CONSTRAINT ex_appointment_robot_overlap "
        "EXCLUDE USING gist (robot_id WITH =, tstzrange(starts_at, ends_at, '[)') WITH &&) "
        f"WHERE ({HOLDS_ROBOT})"
    )
    op.execute(
        "CREATE FUNCTION audit_event_append_only() RETURNS trigger LANGUAGE plpgsql AS $$ "
        f"BEGIN RAISE EXCEPTION '{APPEND_ONLY_MESSAGE}' USING ERRCODE = '42501'; END $$"
    )
    op.execute(
        "CREATE TRIGGER audit_event_no_change BEFORE UPDATE OR DELETE ON audit_event "
        "FOR EACH ROW EXECUTE FUNCTION audit_event_append_only()"
    )
    op.execute(
        "CREATE TRIGGER audit_event_no_truncate BEFORE TRUNCATE ON audit_event "
        "FOR EACH STATEMENT EXECUTE FUNCTION audit_event_append_only()"
    )


def _upgrade_sqlite() -> None:
    op.execute(
        "CREATE TRIGGER appointment_robot_overlap_insert BEFORE INSERT ON appointment "
        f"WHEN NEW.{HOLDS_ROBOT} AND {_overlap_exists(False)} "
        f"BEGIN SELECT RAISE(ABORT, '{OVERLAP_MESSAGE}'); END"
    )
    op.execute(
        "CREATE TRIGGER appointment_robot_overlap_update "
        "BEFORE UPDATE OF robot_id, starts_at, ends_at, status ON appointment "
        f"WHEN NEW.{HOLDS_ROBOT} AND {_overlap_exists(True)} "
        f"BEGIN SELECT RAISE(ABORT, '{OVERLAP_MESSAGE}'); END"
    )
    for verb in ("UPDATE", "DELETE"):
        op.execute(
            f"CREATE TRIGGER audit_event_no_{verb.lower()} BEFORE {verb} ON audit_event "
            f"BEGIN SELECT RAISE(ABORT, '{APPEND_ONLY_MESSAGE}'); END"
        )


def _downgrade_postgresql() -> None:
    op.execute("DROP TRIGGER IF EXISTS audit_event_no_truncate ON audit_event")
    op.execute("DROP TRIGGER IF EXISTS audit_event_no_change ON audit_event")
    op.execute("DROP FUNCTION IF EXISTS audit_event_append_only()")
    op.execute("ALTER TABLE appointment DROP CONSTRAINT IF EXISTS ex_appointment_robot_overlap")


def _downgrade_sqlite() -> None:
    for name in (
        "appointment_robot_overlap_insert",
        "appointment_robot_overlap_update",
        "audit_event_no_update",
        "audit_event_no_delete",
    ):
        op.execute(f"DROP TRIGGER IF EXISTS {name}")


def upgrade() -> None:
    op.create_table(
        "audit_event",
        sa.Column("seq", sa.Integer(), autoincrement=False, nullable=False),
        sa.Column("recorded_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column(
            "actor_kind", sa.String(length=16), nullable=False, comment="user, robot or system"
        ),
        sa.Column("actor_id", sa.Uuid(), nullable=True),
        sa.Column("actor_role", sa.String(length=16), nullable=True),
        sa.Column(
            "action",
            sa.Enum("C", "R", "U", "D", "E", name="auditaction", native_enum=False, length=32),
            nullable=False,
        ),
        sa.Column("entity_type", sa.String(length=32), nullable=False),
        sa.Column("entity_id", sa.String(length=64), nullable=True),
        sa.Column("patient_id", sa.Uuid(), nullable=True),
        sa.Column(
            "outcome",
            sa.Enum(
                "success", "denied", "failure", name="auditoutcome", native_enum=False, length=32
            ),
            nullable=False,
        ),
        sa.Column("break_glass", sa.Boolean(), nullable=False),
        sa.Column("reason", sa.Text(), nullable=True),
        sa.Column("request_id", sa.String(length=64), nullable=True),
        sa.Column("source_ip", sa.String(length=64), nullable=True),
        sa.Column("detail", sa.JSON(), nullable=True),
        sa.Column("prev_mac", sa.String(length=64), nullable=False),
        sa.Column("mac", sa.String(length=64), nullable=False),
        sa.PrimaryKeyConstraint("seq", name=op.f("pk_audit_event")),
    )
    with op.batch_alter_table("audit_event", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_audit_event_patient_id"), ["patient_id"], unique=False)

    op.create_table(
        "patient",
        sa.Column("identifier", sa.String(length=64), nullable=False, comment="hospital MRN"),
        sa.Column("family_name", sa.String(length=200), nullable=False),
        sa.Column("given_name", sa.String(length=200), nullable=False),
        sa.Column("birth_date", sa.Date(), nullable=True),
        sa.Column(
            "gender",
            sa.Enum(
                "male",
                "female",
                "other",
                "unknown",
                name="administrativegender",
                native_enum=False,
                length=32,
            ),
            nullable=False,
        ),
        sa.Column(
            "ward", sa.String(length=100), nullable=True, comment="location, e.g. ward and bed"
        ),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_patient")),
        sa.UniqueConstraint("identifier", name=op.f("uq_patient_identifier")),
    )
    op.create_table(
        "refresh_token",
        sa.Column("token_hash", sa.String(length=64), nullable=False),
        sa.Column(
            "subject_kind",
            sa.Enum("user", "robot", name="subjectkind", native_enum=False, length=32),
            nullable=False,
        ),
        sa.Column("subject_id", sa.Uuid(), nullable=False),
        sa.Column("family_id", sa.Uuid(), nullable=False, comment="one sign-in's chain"),
        sa.Column("issued_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("idle_expires_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("absolute_expires_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("revoked_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_refresh_token")),
        sa.UniqueConstraint("token_hash", name=op.f("uq_refresh_token_token_hash")),
    )
    with op.batch_alter_table("refresh_token", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_refresh_token_family_id"), ["family_id"], unique=False)
        batch_op.create_index(
            batch_op.f("ix_refresh_token_subject_id"), ["subject_id"], unique=False
        )

    op.create_table(
        "robot",
        sa.Column("serial_number", sa.String(length=64), nullable=False),
        sa.Column("display_name", sa.String(length=200), nullable=False),
        sa.Column("location", sa.String(length=200), nullable=True),
        sa.Column(
            "status",
            sa.Enum(
                "available",
                "busy",
                "offline",
                "maintenance",
                name="robotstatus",
                native_enum=False,
                length=32,
            ),
            nullable=False,
        ),
        sa.Column("secret_hash", sa.String(length=256), nullable=False),
        sa.Column("device_key_sealed", sa.LargeBinary(), nullable=False),
        sa.Column("credentials_rotated_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_robot")),
        sa.UniqueConstraint("serial_number", name=op.f("uq_robot_serial_number")),
    )
    op.create_table(
        "user_account",
        sa.Column("username", sa.String(length=64), nullable=False),
        sa.Column("display_name", sa.String(length=200), nullable=False),
        sa.Column(
            "role",
            sa.Enum("admin", "physician", "nurse", name="role", native_enum=False, length=32),
            nullable=False,
        ),
        sa.Column("password_hash", sa.String(length=256), nullable=False),
        sa.Column("active", sa.Boolean(), nullable=False),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_user_account")),
        sa.UniqueConstraint("username", name=op.f("uq_user_account_username")),
    )
    op.create_table(
        "appointment",
        sa.Column("robot_id", sa.Uuid(), nullable=False),
        sa.Column("patient_id", sa.Uuid(), nullable=False),
        sa.Column("practitioner_id", sa.Uuid(), nullable=False),
        sa.Column("nurse_id", sa.Uuid(), nullable=False),
        sa.Column("starts_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ends_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column(
            "status",
            sa.Enum(
                "proposed",
                "booked",
                "arrived",
                "fulfilled",
                "cancelled",
                "noshow",
                name="appointmentstatus",
                native_enum=False,
                length=32,
            ),
            nullable=False,
        ),
        sa.Column("description", sa.String(length=500), nullable=True),
        sa.Column("cancellation_reason", sa.Text(), nullable=True),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint("ends_at > starts_at", name=op.f("ck_appointment_ends_after_start")),
        sa.ForeignKeyConstraint(
            ["nurse_id"], ["user_account.id"], name=op.f("fk_appointment_nurse_id_user_account")
        ),
        sa.ForeignKeyConstraint(
            ["patient_id"], ["patient.id"], name=op.f("fk_appointment_patient_id_patient")
        ),
        sa.ForeignKeyConstraint(
            ["practitioner_id"],
            ["user_account.id"],
            name=op.f("fk_appointment_practitioner_id_user_account"),
        ),
        sa.ForeignKeyConstraint(
            ["robot_id"], ["robot.id"], name=op.f("fk_appointment_robot_id_robot")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_appointment")),
    )
    with op.batch_alter_table("appointment", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_appointment_nurse_id"), ["nurse_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_appointment_patient_id"), ["patient_id"], unique=False)
        batch_op.create_index(
            batch_op.f("ix_appointment_practitioner_id"), ["practitioner_id"], unique=False
        )
        batch_op.create_index("ix_appointment_robot_time", ["robot_id", "starts_at"], unique=False)

    op.create_table(
        "break_glass_grant",
        sa.Column("user_id", sa.Uuid(), nullable=False),
        sa.Column("patient_id", sa.Uuid(), nullable=False),
        sa.Column("reason", sa.Text(), nullable=False),
        sa.Column("granted_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("expires_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.ForeignKeyConstraint(
            ["patient_id"], ["patient.id"], name=op.f("fk_break_glass_grant_patient_id_patient")
        ),
        sa.ForeignKeyConstraint(
            ["user_id"], ["user_account.id"], name=op.f("fk_break_glass_grant_user_id_user_account")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_break_glass_grant")),
    )
    with op.batch_alter_table("break_glass_grant", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_break_glass_grant_patient_id"), ["patient_id"], unique=False
        )
        batch_op.create_index(batch_op.f("ix_break_glass_grant_user_id"), ["user_id"], unique=False)

    op.create_table(
        "care_team_member",
        sa.Column("id", sa.Integer(), autoincrement=True, nullable=False),
        sa.Column("patient_id", sa.Uuid(), nullable=False),
        sa.Column("practitioner_id", sa.Uuid(), nullable=False),
        sa.Column("assigned_at", sa.DateTime(timezone=True), nullable=False),
        sa.ForeignKeyConstraint(
            ["patient_id"],
            ["patient.id"],
            name=op.f("fk_care_team_member_patient_id_patient"),
            ondelete="CASCADE",
        ),
        sa.ForeignKeyConstraint(
            ["practitioner_id"],
            ["user_account.id"],
            name=op.f("fk_care_team_member_practitioner_id_user_account"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_care_team_member")),
        sa.UniqueConstraint(
            "patient_id", "practitioner_id", name=op.f("uq_care_team_member_patient_id")
        ),
    )
    with op.batch_alter_table("care_team_member", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_care_team_member_patient_id"), ["patient_id"], unique=False
        )
        batch_op.create_index(
            batch_op.f("ix_care_team_member_practitioner_id"), ["practitioner_id"], unique=False
        )

    op.create_table(
        "encounter",
        sa.Column("appointment_id", sa.Uuid(), nullable=True),
        sa.Column("robot_id", sa.Uuid(), nullable=False),
        sa.Column("patient_id", sa.Uuid(), nullable=False),
        sa.Column("practitioner_id", sa.Uuid(), nullable=False),
        sa.Column("nurse_id", sa.Uuid(), nullable=False),
        sa.Column(
            "status",
            sa.Enum(
                "planned",
                "in-progress",
                "completed",
                "cancelled",
                name="encounterstatus",
                native_enum=False,
                length=32,
            ),
            nullable=False,
        ),
        sa.Column(
            "period_start",
            sa.DateTime(timezone=True),
            nullable=False,
            comment="actualPeriod.start, UTC",
        ),
        sa.Column("duration_s", sa.Double(), nullable=True, comment="seconds"),
        sa.Column("comments", sa.Text(), nullable=True, comment="the physician's notes (PHI)"),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("updated_at", sa.DateTime(timezone=True), nullable=False),
        sa.CheckConstraint(
            "duration_s IS NULL OR duration_s >= 0", name=op.f("ck_encounter_duration_nonnegative")
        ),
        sa.ForeignKeyConstraint(
            ["appointment_id"],
            ["appointment.id"],
            name=op.f("fk_encounter_appointment_id_appointment"),
        ),
        sa.ForeignKeyConstraint(
            ["nurse_id"], ["user_account.id"], name=op.f("fk_encounter_nurse_id_user_account")
        ),
        sa.ForeignKeyConstraint(
            ["patient_id"], ["patient.id"], name=op.f("fk_encounter_patient_id_patient")
        ),
        sa.ForeignKeyConstraint(
            ["practitioner_id"],
            ["user_account.id"],
            name=op.f("fk_encounter_practitioner_id_user_account"),
        ),
        sa.ForeignKeyConstraint(
            ["robot_id"], ["robot.id"], name=op.f("fk_encounter_robot_id_robot")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_encounter")),
    )
    with op.batch_alter_table("encounter", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_encounter_appointment_id"), ["appointment_id"], unique=False
        )
        batch_op.create_index(batch_op.f("ix_encounter_nurse_id"), ["nurse_id"], unique=False)
        batch_op.create_index(batch_op.f("ix_encounter_patient_id"), ["patient_id"], unique=False)
        batch_op.create_index(
            batch_op.f("ix_encounter_practitioner_id"), ["practitioner_id"], unique=False
        )
        batch_op.create_index(batch_op.f("ix_encounter_robot_id"), ["robot_id"], unique=False)

    op.create_table(
        "distance_measurement",
        sa.Column("encounter_id", sa.Uuid(), nullable=False),
        sa.Column("measured_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("distance_mm", sa.Double(), nullable=False),
        sa.Column("interval_low_mm", sa.Double(), nullable=True),
        sa.Column("interval_high_mm", sa.Double(), nullable=True),
        sa.Column("confidence", sa.Double(), nullable=True, comment="fraction, e.g. 0.99"),
        sa.Column("method", sa.String(length=32), nullable=False),
        sa.Column("per_camera_mm", sa.JSON(), nullable=True),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.ForeignKeyConstraint(
            ["encounter_id"],
            ["encounter.id"],
            name=op.f("fk_distance_measurement_encounter_id_encounter"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_distance_measurement")),
    )
    with op.batch_alter_table("distance_measurement", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_distance_measurement_encounter_id"), ["encounter_id"], unique=False
        )

    op.create_table(
        "media_segment",
        sa.Column("encounter_id", sa.Uuid(), nullable=False),
        sa.Column(
            "kind",
            sa.Enum("video", "audio", "sensor", name="mediakind", native_enum=False, length=32),
            nullable=False,
        ),
        sa.Column(
            "stream", sa.String(length=32), nullable=False, comment="e.g. camera-0, audio, ppn"
        ),
        sa.Column(
            "sequence", sa.Integer(), nullable=False, comment="segment number within the stream"
        ),
        sa.Column("codec", sa.String(length=32), nullable=False),
        sa.Column("container", sa.String(length=16), nullable=True),
        sa.Column("starts_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("ends_at", sa.DateTime(timezone=True), nullable=True),
        sa.Column("storage_key", sa.String(length=512), nullable=False),
        sa.Column("size_bytes", sa.BigInteger(), nullable=False),
        sa.Column("sha256", sa.String(length=64), nullable=False),
        sa.Column("created_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.ForeignKeyConstraint(
            ["encounter_id"], ["encounter.id"], name=op.f("fk_media_segment_encounter_id_encounter")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_media_segment")),
        sa.UniqueConstraint(
            "encounter_id", "stream", "sequence", name=op.f("uq_media_segment_encounter_id")
        ),
        sa.UniqueConstraint("storage_key", name=op.f("uq_media_segment_storage_key")),
    )
    with op.batch_alter_table("media_segment", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_media_segment_encounter_id"), ["encounter_id"], unique=False
        )

    op.create_table(
        "sensor_reading",
        sa.Column(
            "id",
            sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
            autoincrement=True,
            nullable=False,
        ),
        sa.Column("patient_id", sa.Uuid(), nullable=False),
        sa.Column("encounter_id", sa.Uuid(), nullable=True),
        sa.Column("measured_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column(
            "code", sa.String(length=32), nullable=False, comment="e.g. heart-rate, spo2, body-temp"
        ),
        sa.Column("value", sa.Double(), nullable=False),
        sa.Column("unit", sa.String(length=16), nullable=False, comment="UCUM, e.g. /min, %, Cel"),
        sa.Column("source", sa.String(length=64), nullable=True, comment="GATT device address"),
        sa.ForeignKeyConstraint(
            ["encounter_id"],
            ["encounter.id"],
            name=op.f("fk_sensor_reading_encounter_id_encounter"),
        ),
        sa.ForeignKeyConstraint(
            ["patient_id"], ["patient.id"], name=op.f("fk_sensor_reading_patient_id_patient")
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_sensor_reading")),
    )
    with op.batch_alter_table("sensor_reading", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_sensor_reading_encounter_id"), ["encounter_id"], unique=False
        )
        batch_op.create_index(
            "ix_sensor_reading_patient_time", ["patient_id", "measured_at"], unique=False
        )

    op.create_table(
        "wound_measurement",
        sa.Column("encounter_id", sa.Uuid(), nullable=False),
        sa.Column("measured_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("area_mm2", sa.Double(), nullable=False),
        sa.Column("projected_area_mm2", sa.Double(), nullable=True),
        sa.Column("length_mm", sa.Double(), nullable=True),
        sa.Column("width_mm", sa.Double(), nullable=True),
        sa.Column("perimeter_mm", sa.Double(), nullable=True),
        sa.Column("redness", sa.Double(), nullable=True, comment="mean CIELAB a* of the wound bed"),
        sa.Column("infection_grade", sa.Integer(), nullable=True),
        sa.Column("tissue_fractions", sa.JSON(), nullable=True),
        sa.Column("mask_storage_key", sa.String(length=512), nullable=True),
        sa.Column("method", sa.String(length=64), nullable=False),
        sa.Column(
            "drawn_by_id", sa.Uuid(), nullable=True, comment="physician who redrew the ROI, if any"
        ),
        sa.Column("id", sa.Uuid(), nullable=False),
        sa.ForeignKeyConstraint(
            ["drawn_by_id"],
            ["user_account.id"],
            name=op.f("fk_wound_measurement_drawn_by_id_user_account"),
        ),
        sa.ForeignKeyConstraint(
            ["encounter_id"],
            ["encounter.id"],
            name=op.f("fk_wound_measurement_encounter_id_encounter"),
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_wound_measurement")),
    )
    with op.batch_alter_table("wound_measurement", schema=None) as batch_op:
        batch_op.create_index(
            batch_op.f("ix_wound_measurement_encounter_id"), ["encounter_id"], unique=False
        )

    op.create_table(
        "media_frame",
        sa.Column(
            "id",
            sa.BigInteger().with_variant(sa.Integer(), "sqlite"),
            autoincrement=True,
            nullable=False,
        ),
        sa.Column("segment_id", sa.Uuid(), nullable=False),
        sa.Column("frame_index", sa.Integer(), nullable=False),
        sa.Column("captured_at", sa.DateTime(timezone=True), nullable=False),
        sa.Column("rtp_timestamp", sa.BigInteger(), nullable=True, comment="90 kHz clock"),
        sa.Column("byte_offset", sa.BigInteger(), nullable=False),
        sa.Column("size_bytes", sa.Integer(), nullable=False),
        sa.Column("is_keyframe", sa.Boolean(), nullable=False),
        sa.Column("roi", sa.JSON(), nullable=True, comment="ROI polygon, pixels"),
        sa.ForeignKeyConstraint(
            ["segment_id"],
            ["media_segment.id"],
            name=op.f("fk_media_frame_segment_id_media_segment"),
            ondelete="CASCADE",
        ),
        sa.PrimaryKeyConstraint("id", name=op.f("pk_media_frame")),
        sa.UniqueConstraint("segment_id", "frame_index", name=op.f("uq_media_frame_segment_id")),
    )
    with op.batch_alter_table("media_frame", schema=None) as batch_op:
        batch_op.create_index(batch_op.f("ix_media_frame_segment_id"), ["segment_id"], unique=False)

    dialect = op.get_bind().dialect.name
    if dialect == "postgresql":
        _upgrade_postgresql()
    elif dialect == "sqlite":
        _upgrade_sqlite()


def downgrade() -> None:
    dialect = op.get_bind().dialect.name
    if dialect == "postgresql":
        _downgrade_postgresql()
    elif dialect == "sqlite":
        _downgrade_sqlite()
    with op.batch_alter_table("media_frame", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_media_frame_segment_id"))

    op.drop_table("media_frame")
    with op.batch_alter_table("wound_measurement", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_wound_measurement_encounter_id"))

    op.drop_table("wound_measurement")
    with op.batch_alter_table("sensor_reading", schema=None) as batch_op:
        batch_op.drop_index("ix_sensor_reading_patient_time")
        batch_op.drop_index(batch_op.f("ix_sensor_reading_encounter_id"))

    op.drop_table("sensor_reading")
    with op.batch_alter_table("media_segment", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_media_segment_encounter_id"))

    op.drop_table("media_segment")
    with op.batch_alter_table("distance_measurement", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_distance_measurement_encounter_id"))

    op.drop_table("distance_measurement")
    with op.batch_alter_table("encounter", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_encounter_robot_id"))
        batch_op.drop_index(batch_op.f("ix_encounter_practitioner_id"))
        batch_op.drop_index(batch_op.f("ix_encounter_patient_id"))
        batch_op.drop_index(batch_op.f("ix_encounter_nurse_id"))
        batch_op.drop_index(batch_op.f("ix_encounter_appointment_id"))

    op.drop_table("encounter")
    with op.batch_alter_table("care_team_member", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_care_team_member_practitioner_id"))
        batch_op.drop_index(batch_op.f("ix_care_team_member_patient_id"))

    op.drop_table("care_team_member")
    with op.batch_alter_table("break_glass_grant", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_break_glass_grant_user_id"))
        batch_op.drop_index(batch_op.f("ix_break_glass_grant_patient_id"))

    op.drop_table("break_glass_grant")
    with op.batch_alter_table("appointment", schema=None) as batch_op:
        batch_op.drop_index("ix_appointment_robot_time")
        batch_op.drop_index(batch_op.f("ix_appointment_practitioner_id"))
        batch_op.drop_index(batch_op.f("ix_appointment_patient_id"))
        batch_op.drop_index(batch_op.f("ix_appointment_nurse_id"))

    op.drop_table("appointment")
    op.drop_table("user_account")
    op.drop_table("robot")
    with op.batch_alter_table("refresh_token", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_refresh_token_subject_id"))
        batch_op.drop_index(batch_op.f("ix_refresh_token_family_id"))

    op.drop_table("refresh_token")
    op.drop_table("patient")
    with op.batch_alter_table("audit_event", schema=None) as batch_op:
        batch_op.drop_index(batch_op.f("ix_audit_event_patient_id"))

    op.drop_table("audit_event")
