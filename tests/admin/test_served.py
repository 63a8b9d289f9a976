"""The real server on loopback: HTTPS with the local CA, and schema-driven fuzzing.

The fuzzer is schemathesis (``st run``) against the served OpenAPI schema, signed in as an
admin, with every check except ``positive_data_acceptance`` (which expects any schema-valid
body to succeed, but a booking naming a robot that does not exist is rightly refused).
An access token lives only as long as its sign-in, so the sign-in outlasts the run (idle
deadline) and the fuzzer never gives its own account a new password, which would end it
(:mod:`tests.admin.fuzz_hooks`).
"""

from __future__ import annotations

import asyncio
import os
import shutil
import socket
import ssl
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from admin.config import AdminSettings
from admin.launcher import admin_server
from admin.setup import initialise
from tests.admin.fuzz_hooks import SIGNED_IN_USER_ENV
from tests.conftest import TEST_PASSWORD

FUZZ_EXAMPLES = int(os.environ.get("TELEMED_FUZZ_EXAMPLES", "12"))
FUZZ_HOOKS = Path(__file__).with_name("fuzz_hooks.py")


def _prepare(tmp_path: Path, db_url: str) -> tuple[Path, dict[str, str]]:
    workdir = tmp_path / "served"
    env = {
        "TELEMED_DATABASE_URL": db_url,
        "TELEMED_ADMIN_ACCESS_TOKEN_TTL_S": "3600",
        "TELEMED_ADMIN_REFRESH_IDLE_S": "3600",  # the fuzzer's sign-in outlasts the run
        "TELEMED_ADMIN_ARGON2_TIME_COST": "1",
        "TELEMED_ADMIN_ARGON2_MEMORY_KIB": "64",
        "TELEMED_ADMIN_ARGON2_PARALLELISM": "1",
    }
    settings = AdminSettings(
        workdir=workdir,
        database_url=db_url,
        argon2_time_cost=1,
        argon2_memory_kib=64,
        argon2_parallelism=1,
    )
    asyncio.run(initialise(settings, "admin", TEST_PASSWORD))
    return workdir, env


def _token(base: str, verify: ssl.SSLContext | bool = True) -> str:
    r = httpx.post(
        base + "/auth/token",
        verify=verify,
        data={"grant_type": "password", "username": "admin", "password": TEST_PASSWORD},
    )
    assert r.status_code == 200, r.text
    return str(r.json()["access_token"])


def test_https_with_the_local_ca(tmp_path: Path, db_url: str) -> None:
    workdir, env = _prepare(tmp_path, db_url)
    with admin_server(workdir, tls=True, env=env) as server:
        assert server.ca_file is not None and server.base_url.startswith("https://")
        ca = ssl.create_default_context(cafile=str(server.ca_file))
        assert httpx.get(server.base_url + "/health", verify=ca).json()["status"] == "ok"
        with pytest.raises(httpx.ConnectError, match="CERTIFICATE_VERIFY_FAILED"):
            httpx.get(server.base_url + "/health", verify=ssl.create_default_context())
        token = _token(server.base_url, ca)
        me = httpx.get(
            server.base_url + "/auth/me", verify=ca, headers={"Authorization": f"Bearer {token}"}
        )
        assert me.json()["role"] == "admin"
        assert httpx.get(server.base_url + "/patients", verify=ca).status_code == 401


def test_free_ports_are_below_the_ephemeral_range() -> None:
    """No outgoing connection or port-0 socket is handed a port the launcher picked."""
    from admin import launcher
    from shared.net.udp import ephemeral_ports

    assert all(1024 <= launcher.free_port() < ephemeral_ports()[0] for _ in range(50))
    assert launcher.address_in_use("[Errno 98] error while attempting to bind on address")
    assert not launcher.address_in_use("Application startup complete.")


def test_a_port_taken_before_the_server_binds_it_is_retried(
    tmp_path: Path, db_url: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The race of a probed port (issue 21): another process listens on the port chosen
    for the server before the server binds it; the launcher starts it again on another."""
    from admin import launcher

    workdir, env = _prepare(tmp_path, db_url)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        busy = int(taken.getsockname()[1])
        picks = iter([busy, launcher.free_port()])
        monkeypatch.setattr(launcher, "free_port", lambda: next(picks))
        with admin_server(workdir, env=env) as server:
            assert not server.base_url.endswith(f":{busy}")
            assert httpx.get(server.base_url + "/health").json()["status"] == "ok"


def test_schema_fuzzing_finds_nothing(tmp_path: Path, db_url: str) -> None:
    st = shutil.which("st", path=str(Path(sys.executable).parent)) or shutil.which("st")
    assert st, "schemathesis (the [dev] extra) is required"
    workdir, env = _prepare(tmp_path, db_url)
    with admin_server(workdir, env=env) as server:
        token = _token(server.base_url)
        me = httpx.get(server.base_url + "/auth/me", headers={"Authorization": f"Bearer {token}"})
        assert me.status_code == 200, me.text
        hooks_env = {
            **os.environ,
            "SCHEMATHESIS_HOOKS": str(FUZZ_HOOKS),
            SIGNED_IN_USER_ENV: str(me.json()["id"]),
        }
        proc = subprocess.run(  # noqa: S603
            [
                st,
                "run",
                server.base_url + "/openapi.json",
                "-H",
                f"Authorization: Bearer {token}",
                "--checks",
                "all",
                "--exclude-checks",
                "positive_data_acceptance",
                "--max-examples",
                str(FUZZ_EXAMPLES),
                "--workers",
                "1",
                "--seed",
                "20261214",
                "--no-color",
                "--generation-database",
                "none",
            ],
            capture_output=True,
            text=True,
            timeout=900,
            check=False,
            cwd=tmp_path,
            env=hooks_env,
        )
        summary = proc.stdout[-3000:]
        counts = [ln.strip() for ln in summary.splitlines() if " generated, " in ln]
        print(f"schemathesis ({db_url.split(':')[0]}): {counts}")  # shown with pytest -s
        assert proc.returncode == 0, summary
        assert " passed" in summary and "failures" not in summary.split("Test cases:")[-1]
        # The run was authenticated throughout (its sign-in still live): its requests reached
        # the handlers and were audited.
        audit = httpx.get(
            server.base_url + "/audit",
            params={"limit": 1},
            headers={"Authorization": f"Bearer {token}"},
        )
        assert audit.status_code == 200 and audit.json()["total"] > 50
