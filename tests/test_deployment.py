"""The compose file and Dockerfile: they parse and name only things that exist.

No Docker engine runs here, so this checks the files against the code instead: images and
services referenced, ports published vs. listened on, and every command a container runs.
"""

from __future__ import annotations

import re
import shlex
import subprocess
from pathlib import Path
from typing import Any

import pytest
import yaml

from admin.config import AdminSettings
from shared.config import ServiceSettings
from tests.conftest import run_telemed

ROOT = Path(__file__).resolve().parents[1]


def compose() -> dict[str, Any]:
    data = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert isinstance(data, dict)
    return data


def _telemed(*args: str) -> subprocess.CompletedProcess[str]:
    return run_telemed(*args, timeout=60)


def test_services_and_dependencies_exist() -> None:
    services = compose()["services"]
    assert set(services) == {"db", "migrate", "admin", "file-server"}
    assert services["db"]["image"].startswith("postgres:")
    assert "pg_isready" in " ".join(services["db"]["healthcheck"]["test"])
    for name, svc in services.items():
        for dep, cond in (svc.get("depends_on") or {}).items():
            assert dep in services, f"{name} depends on unknown {dep}"
            assert cond["condition"] in ("service_healthy", "service_completed_successfully")
        if "build" in svc:
            assert (ROOT / svc["build"] / "Dockerfile").is_file()
        for vol in svc.get("volumes", []):
            assert vol.split(":")[0] in compose()["volumes"], vol


def test_migrate_runs_alembic_on_the_shipped_config() -> None:
    cmd = compose()["services"]["migrate"]["command"]
    assert cmd[:3] == ["alembic", "-c", "/app/alembic.ini"] and cmd[-2:] == ["upgrade", "head"]
    assert "COPY pyproject.toml README.md alembic.ini ./" in (ROOT / "Dockerfile").read_text()
    assert (ROOT / "alembic.ini").is_file() and (ROOT / "migrations" / "env.py").is_file()


@pytest.mark.parametrize("service", ["admin", "file-server"])
def test_service_commands_exist_and_port_matches(service: str) -> None:
    svc = compose()["services"][service]
    script = svc["command"][-1]
    published = {p.split(":")[1] for p in svc["ports"]}
    for part in script.split("&&"):
        argv = shlex.split(part.replace("exec ", "").replace("${TELEMED_MEDIA_HOST:-", "{"))
        assert argv[0] == "telemed"
        help_run = _telemed(*argv[1:3], "--help")
        assert help_run.returncode == 0, help_run.stderr
        for opt in (a for a in argv if a.startswith("--")):
            assert opt in help_run.stdout, f"{opt} is not an option of {argv[1:3]}"
        if "--port" in argv:
            assert argv[argv.index("--port") + 1] in published
    dockerfile = (ROOT / "Dockerfile").read_text()
    cmd = re.search(r"^CMD (\[.*\])$", dockerfile, re.M)
    assert cmd is not None and '"8443"' in cmd.group(1) and "EXPOSE 8443" in dockerfile


def test_environment_names_are_settings() -> None:
    admin = compose()["services"]["admin"]["environment"]
    assert "TELEMED_DATABASE_URL" in admin
    known = {"TELEMED_DATABASE_URL", "TELEMED_WORKDIR", "TELEMED_ADMIN_PASSWORD"}
    known |= {f"TELEMED_ADMIN_{name.upper()}" for name in AdminSettings.model_fields}
    assert set(admin) <= known
    assert "database_url" in ServiceSettings.model_fields
    url = admin["TELEMED_DATABASE_URL"]
    assert url.startswith("postgresql+asyncpg://") and "@db:5432/" in url


def test_no_secret_is_committed() -> None:
    text = (ROOT / "docker-compose.yml").read_text()
    assert "${POSTGRES_PASSWORD:?" in text and "${TELEMED_ADMIN_PASSWORD:?" in text
    assert not (ROOT / ".env").exists()
