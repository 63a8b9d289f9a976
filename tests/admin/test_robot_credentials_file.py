"""``telemed admin robot add ... --credentials-out FILE``: the robot's credentials file.

Drives the real command line (a child process) on an embedded workdir, as an installer does.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
from pathlib import Path

import pytest
from cryptography import x509

from tests.conftest import run_telemed

KEYS = {
    "robot_id",
    "serial_number",
    "client_secret",
    "device_key_hex",
    "ca_pem",
    "admin_url",
    "server_url",
}
ENV = {
    **{k: v for k, v in os.environ.items() if k not in ("TELEMED_DATABASE_URL", "TELEMED_WORKDIR")},
    "TELEMED_ADMIN_ARGON2_TIME_COST": "1",
    "TELEMED_ADMIN_ARGON2_MEMORY_KIB": "64",
    "TELEMED_ADMIN_ARGON2_PARALLELISM": "1",
    "TELEMED_ADMIN_PASSWORD": "correct-horse-battery",
}


def telemed(*args: str, workdir: Path) -> subprocess.CompletedProcess[str]:
    return run_telemed(*args, "--workdir", str(workdir), env=ENV)


@pytest.fixture
def workdir(tmp_path: Path) -> Path:
    w = tmp_path / "w"
    proc = telemed("admin", "init", workdir=w)
    assert proc.returncode == 0, proc.stderr
    return w


def test_credentials_file_is_private_complete_and_never_overwritten(
    workdir: Path, tmp_path: Path
) -> None:
    out = tmp_path / "robot-1.json"
    proc = telemed(
        "admin", "robot", "add", "RB-1", "--name", "r1", "--credentials-out", str(out),
        workdir=workdir,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)  # which robot: the secrets go to the file only
    assert set(printed) == {"id", "robot", "credentials_file"}
    assert printed["id"] == printed["robot"]["id"] and "client_secret" not in proc.stdout

    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    creds = json.loads(out.read_text())
    assert set(creds) == KEYS
    assert all(isinstance(v, str) for v in creds.values())
    assert creds["robot_id"] == printed["robot"]["id"]
    assert creds["serial_number"] == "RB-1" == printed["robot"]["serial_number"]
    assert len(creds["client_secret"]) >= 20
    assert len(creds["device_key_hex"]) == 64
    assert len(bytes.fromhex(creds["device_key_hex"])) == 32
    assert creds["admin_url"] == "https://127.0.0.1:8443"
    assert creds["server_url"] == "https://127.0.0.1:8444"
    # The CA that signed the services' certificate, as the workdir holds it.
    assert creds["ca_pem"] == (workdir / "tls" / "ca.pem").read_text()
    ca = x509.load_pem_x509_certificate(creds["ca_pem"].encode())
    server = x509.load_pem_x509_certificate((workdir / "tls" / "server.pem").read_bytes())
    assert server.issuer == ca.subject
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca

    before = out.read_bytes()
    again = telemed(
        "admin", "robot", "add", "RB-2", "--name", "r2", "--credentials-out", str(out),
        workdir=workdir,
    )  # fmt: skip
    assert again.returncode != 0 and again.stdout == ""
    assert len(again.stderr.strip().splitlines()) == 1, again.stderr
    assert again.stderr.startswith("telemed: error:") and "exists" in again.stderr
    assert out.read_bytes() == before
    assert stat.S_IMODE(out.stat().st_mode) == 0o600
    # Refused before enrolment: no robot whose only secret was never saved.
    robots = json.loads(telemed("admin", "robot", "list", workdir=workdir).stdout)
    assert [r["serial_number"] for r in robots["items"]] == ["RB-1"]


def test_service_urls_can_be_named(workdir: Path, tmp_path: Path) -> None:
    out = tmp_path / "robot-7.json"
    proc = telemed(
        "admin", "robot", "add", "RB-7", "--name", "r7", "--credentials-out", str(out),
        "--admin-url", "https://admin.hospital.example:9443",
        "--server-url", "https://files.hospital.example", workdir=workdir,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    creds = json.loads(out.read_text())
    assert creds["admin_url"] == "https://admin.hospital.example:9443"
    assert creds["server_url"] == "https://files.hospital.example"

    bad = telemed(
        "admin", "robot", "add", "RB-8", "--name", "r8", "--credentials-out",
        str(tmp_path / "robot-8.json"), "--server-url", "files.hospital.example",
        workdir=workdir,
    )  # fmt: skip
    assert bad.returncode != 0 and len(bad.stderr.strip().splitlines()) == 1, bad.stderr
    assert "--server-url" in bad.stderr
    assert not (tmp_path / "robot-8.json").exists()
