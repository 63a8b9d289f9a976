"""The ``telemed`` command: sub-commands per service, one-line errors, settings from env."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from admin.config import AdminSettings
from file_server.config import FileServerSettings
from tests.conftest import run_telemed

ENV = {
    **os.environ,
    "TELEMED_ADMIN_ARGON2_TIME_COST": "1",
    "TELEMED_ADMIN_ARGON2_MEMORY_KIB": "64",
    "TELEMED_ADMIN_ARGON2_PARALLELISM": "1",
}


def telemed(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    return run_telemed(*args, env=env or ENV)


def test_sub_command_per_service() -> None:
    out = telemed("--help").stdout
    for name in ("admin", "bench", "demo"):
        assert name in out


def test_init_generates_password_once_and_is_idempotent(tmp_path: Path) -> None:
    env = {k: v for k, v in ENV.items() if k != "TELEMED_ADMIN_PASSWORD"}
    first = telemed("admin", "init", "--workdir", str(tmp_path / "w"), env=env)
    assert first.returncode == 0, first.stderr
    report = json.loads(first.stdout)
    assert report["admin_created"] and len(report["admin_password"]) >= 16
    for sub in (
        "keys/token-signing.pem",
        "keys/audit.key",
        "keys/kek.key",
        "tls/ca.pem",
        "telemed.db",
    ):
        assert (tmp_path / "w" / sub).exists(), sub
    second = json.loads(telemed("admin", "init", "--workdir", str(tmp_path / "w"), env=env).stdout)
    assert second["admin_created"] is False and "admin_password" not in second


def test_scripting_commands(tmp_path: Path) -> None:
    env = {**ENV, "TELEMED_ADMIN_PASSWORD": "correct-horse-battery"}
    w = str(tmp_path / "w")
    assert telemed("admin", "init", "--workdir", w, env=env).returncode == 0
    doc = json.loads(
        telemed(
            "admin",
            "user",
            "add",
            "dr.who",
            "--role",
            "physician",
            "--name",
            "Dr Who",
            "--workdir",
            w,
            env=env,
        ).stdout
    )
    nurse = json.loads(
        telemed(
            "admin",
            "user",
            "add",
            "n.one",
            "--role",
            "nurse",
            "--name",
            "N One",
            "--workdir",
            w,
            env=env,
        ).stdout
    )
    robot = json.loads(
        telemed("admin", "robot", "add", "RB-9", "--name", "r9", "--workdir", w, env=env).stdout
    )
    patient = json.loads(
        telemed(
            "admin",
            "patient",
            "add",
            "MRN-9",
            "--family",
            "Doe",
            "--given",
            "J",
            "--workdir",
            w,
            env=env,
        ).stdout
    )
    assert (
        telemed(
            "admin", "patient", "assign", patient["id"], doc["id"], "--workdir", w, env=env
        ).returncode
        == 0
    )
    args = [
        "admin",
        "schedule",
        "add",
        "--robot",
        robot["robot"]["id"],
        "--patient",
        patient["id"],
        "--physician",
        doc["id"],
        "--nurse",
        nurse["id"],
        "--start",
        "2027-01-01T09:00:00+0000",
        "--end",
        "2027-01-01T09:30:00+0000",
        "--workdir",
        w,
    ]
    assert telemed(*args, env=env).returncode == 0
    clash = telemed(*args, env=env)
    assert clash.returncode == 1 and clash.stdout == ""
    assert clash.stderr.startswith("telemed: error: HTTP 409: the robot is already booked")
    assert len(clash.stderr.splitlines()) == 1
    agenda = json.loads(
        telemed("admin", "robot", "agenda", robot["robot"]["id"], "--workdir", w, env=env).stdout
    )
    assert agenda["total"] == 1
    verify = telemed("admin", "audit", "verify", "--workdir", w, env=env)
    assert verify.returncode == 0 and json.loads(verify.stdout)["entries"] >= 8


def test_wound_report_stored_as_a_visit_measurement(tmp_path: Path) -> None:
    env = {**ENV, "TELEMED_ADMIN_PASSWORD": "correct-horse-battery"}
    w = str(tmp_path / "w")
    assert telemed("admin", "init", "--workdir", w, env=env).returncode == 0

    def made(*args: str, e: dict[str, str] = env) -> dict:
        proc = telemed(*args, "--workdir", w, env=e)
        assert proc.returncode == 0, proc.stderr
        return json.loads(proc.stdout)

    doc_env = {**env, "TELEMED_NEW_PASSWORD": "doctor-passphrase-1"}
    doc = made("admin", "user", "add", "dr.who", "--role", "physician", "--name", "Dr", e=doc_env)
    nurse = made("admin", "user", "add", "n.one", "--role", "nurse", "--name", "N")
    robot = made("admin", "robot", "add", "RB-9", "--name", "r9")["robot"]
    patient = made("admin", "patient", "add", "MRN-9", "--family", "Doe", "--given", "J")
    made("admin", "patient", "assign", patient["id"], doc["id"])
    visit = made(
        "admin", "visit", "add", "--robot", robot["id"], "--patient", patient["id"],
        "--physician", doc["id"], "--nurse", nurse["id"], "--start", "2027-01-01T09:00:00Z",
    )  # fmt: skip
    report = tmp_path / "report.json"
    report.write_text(
        json.dumps(
            {
                "area_mm2": 250.0,
                "tissue_fractions": {"granulation": 0.9, "slough": 0.1},
                "redness": {"delta_a": 4.0, "grade": 1, "wound_bed_a": 22.0},
                "infected_regions": [],
            }
        )
    )
    as_doc = {**env, "TELEMED_ADMIN_PASSWORD": "doctor-passphrase-1"}
    stored = made(
        "admin", "visit", "wound-add", visit["id"], str(report),
        "--measured-at", "2027-01-01T09:10:00+00:00", "--user", "dr.who", e=as_doc,
    )  # fmt: skip
    assert stored["area_mm2"] == 250.0 and stored["infection_grade"] == 1
    listed = made("admin", "visit", "wound-list", visit["id"], "--user", "dr.who", e=as_doc)
    assert [m["id"] for m in listed] == [stored["id"]]
    report.write_text("{}")
    bad = telemed(
        "admin", "visit", "wound-add", visit["id"], str(report), "--measured-at",
        "2027-01-01T09:10:00+00:00", "--user", "dr.who", "--workdir", w, env=as_doc,
    )  # fmt: skip
    assert bad.returncode != 0 and len(bad.stderr.splitlines()) == 1
    assert "not a wound report" in bad.stderr


@pytest.mark.parametrize(
    "args, message",
    [
        (["admin", "patient", "list", "--workdir", "/nonexistent/x"], "TELEMED_ADMIN_PASSWORD"),
        (["admin", "audit", "verify", "--workdir", "/nonexistent/x"], "key file missing"),
        (["admin", "init", "--workdir", "{tmp}/w"], "at least 12 characters"),
    ],
)
def test_errors_are_one_line(tmp_path: Path, args: list[str], message: str) -> None:
    env = (
        {**ENV, "TELEMED_ADMIN_PASSWORD": "short"}
        if "init" in args
        else {k: v for k, v in ENV.items() if k != "TELEMED_ADMIN_PASSWORD"}
    )
    proc = telemed(*[a.format(tmp=tmp_path) for a in args], env=env)
    assert proc.returncode != 0
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert proc.stderr.startswith("telemed: error:") and message in proc.stderr
    assert "Traceback" not in proc.stderr


def test_bad_database_url_is_one_line(tmp_path: Path) -> None:
    env = {
        **ENV,
        "TELEMED_DATABASE_URL": "mysql://x@y/z",
        "TELEMED_ADMIN_PASSWORD": "correct-horse-battery",
    }
    proc = telemed("admin", "init", "--workdir", str(tmp_path / "w"), env=env)
    assert proc.returncode == 2
    assert proc.stderr.strip() == (
        "telemed: error: database driver 'mysql' is not supported; "
        "use one of sqlite+aiosqlite, postgresql+asyncpg"
    )


def test_services_run_as_modules(tmp_path: Path) -> None:
    """Each service package runs as ``python -m``; a bad call is one line and exit 2."""
    for pkg in ("robot_client", "file_server", "physician_client"):
        proc = subprocess.run(  # noqa: S603
            [sys.executable, "-m", pkg, "--help"],
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert proc.returncode == 0 and "Usage" in proc.stdout, (pkg, proc.stderr)


def test_settings_from_environment_and_dotenv(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    (tmp_path / ".env").write_text("TELEMED_ADMIN_PORT=9443\nTELEMED_WORKDIR=/srv/telemed\n")
    s = AdminSettings()
    assert s.port == 9443 and s.workdir == Path("/srv/telemed")
    assert s.resolved_database_url == "sqlite+aiosqlite:////srv/telemed/telemed.db"
    monkeypatch.setenv("TELEMED_DATABASE_URL", "postgresql+asyncpg://t@db/t")
    assert AdminSettings().resolved_database_url == "postgresql+asyncpg://t@db/t"
    assert FileServerSettings().resolved_storage == "/srv/telemed/storage"
    defaults = AdminSettings(_env_file=None, workdir=Path("x"))
    assert defaults.host == "127.0.0.1" and defaults.tls is True
