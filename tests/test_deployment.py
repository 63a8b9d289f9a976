"""The deployment: docker-compose.yml and the Dockerfile, checked against the code.

No Docker engine runs here. Debian's ``docker-compose`` (1.29, installed by ``./dev test`` and
``.ci/run``) resolves the file without one: ``config`` interpolates the environment, merges the
anchors and fails on a missing secret. The resolved file is then checked against the services'
pydantic settings (every ``TELEMED_*`` variable a real setting of the service that gets it, the
values valid, nothing required left unset), their command lines (every option one the command
has), the ports (published = listened on = announced), health checks, the one-shot migration
the services wait for, and named volumes. Compose v2 (``docker compose``) is not packaged for
Debian 12, so no test waits on it: docker-compose 1.29 resolves the same file.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
from collections.abc import Iterator
from pathlib import Path
from typing import Any
from urllib.parse import parse_qs, urlsplit

import pytest
import yaml
from pydantic import AliasChoices
from pydantic_settings import BaseSettings

from admin.config import AdminSettings
from file_server.config import FileServerSettings
from robot_client.config import RobotSettings
from tests.conftest import run_telemed

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"

#: The secrets (and the one address) compose demands, with dummy values.
REQUIRED = {
    "POSTGRES_PASSWORD": "dummy-db-password",
    "TELEMED_ADMIN_PASSWORD": "dummy-admin-password",
    "MINIO_ROOT_PASSWORD": "dummy-s3-password",
    "PUBLIC_HOST": "192.0.2.10",
}
SECRETS = ("POSTGRES_PASSWORD", "TELEMED_ADMIN_PASSWORD", "MINIO_ROOT_PASSWORD")
#: ``telemed`` sub-command -> the settings class its service reads.
SETTINGS: dict[str, type[BaseSettings]] = {
    "admin": AdminSettings,
    "server": FileServerSettings,
    "robot": RobotSettings,
}
#: Variables the commands read from the environment directly (not settings), and where.
DIRECT = {"TELEMED_ADMIN_PASSWORD": ROOT / "admin" / "cli.py"}
LONG_RUNNING = ("db", "minio", "admin", "file-server", "robot")
ONE_SHOT = ("bucket", "migrate", "robot-enrol")


def compose_env(**changes: str | None) -> dict[str, str]:
    """The caller's environment without anything compose interpolates, plus the dummies."""
    env = {
        k: v
        for k, v in os.environ.items()
        if k not in REQUIRED and k != "MINIO_ROOT_USER" and not k.startswith("COMPOSE_")
    }
    env.update(REQUIRED)
    for key, value in changes.items():
        if value is None:
            env.pop(key, None)
        else:
            env[key] = value
    return env


def docker_compose(*args: str, env: dict[str, str]) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("docker-compose")
    if exe is None:  # ./dev test and .ci/run install it: never a skip
        pytest.fail("docker-compose is missing: apt-get install docker-compose (./dev test does)")
    return subprocess.run(  # noqa: S603
        [exe, "-f", str(COMPOSE), *args],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
        env=env,
        cwd=ROOT,
    )


@pytest.fixture(scope="module")
def config() -> dict[str, Any]:
    """``docker-compose config``'s resolved file (interpolated, anchors merged)."""
    run = docker_compose("config", env=compose_env())
    assert run.returncode == 0, run.stderr
    data = yaml.safe_load(run.stdout)
    assert isinstance(data, dict)
    return data


@pytest.fixture(scope="module")
def services(config: dict[str, Any]) -> dict[str, dict[str, Any]]:
    result: dict[str, dict[str, Any]] = config["services"]
    return result


def argv_of(svc: dict[str, Any]) -> list[str]:
    """The container's command as a list (``sh -ec SCRIPT`` stays three items)."""
    cmd = svc.get("command") or []
    return shlex.split(cmd) if isinstance(cmd, str) else list(cmd)


def telemed_commands(svc: dict[str, Any]) -> Iterator[list[str]]:
    """Each ``telemed ...`` invocation a service runs, directly or in its shell script."""
    argv = argv_of(svc)
    if argv[:1] == ["telemed"]:
        yield argv
    elif argv[:1] == ["sh"]:
        script = argv[-1].replace("\\\n", " ")
        for line in script.splitlines():
            words = shlex.split(line)
            if "telemed" in words:
                yield words[words.index("telemed") :]


def settings_class(svc: dict[str, Any]) -> type[BaseSettings] | None:
    groups = {cmd[1] for cmd in telemed_commands(svc)}
    assert len(groups) <= 1, groups
    return SETTINGS[groups.pop()] if groups else None


def env_names(cls: type[BaseSettings]) -> set[str]:
    """The environment variables a settings class reads (its prefix, or a field's aliases)."""
    prefix = str(cls.model_config.get("env_prefix", "")).upper()
    names = set()
    for name, field in cls.model_fields.items():
        alias = field.validation_alias
        if isinstance(alias, AliasChoices):
            names |= {c.upper() for c in alias.choices if isinstance(c, str) and c.isupper()}
        else:
            names.add(prefix + name.upper())
    return names


def environment(svc: dict[str, Any]) -> dict[str, str]:
    env = svc.get("environment") or {}
    if isinstance(env, list):
        env = dict(item.split("=", 1) for item in env)
    return {k: str(v) for k, v in env.items()}


def load_settings(
    cls: type[BaseSettings], svc: dict[str, Any], monkeypatch: pytest.MonkeyPatch
) -> Any:
    """The settings the service's process builds from its compose environment alone."""
    for key in list(os.environ):
        if key.startswith("TELEMED_") or key.startswith("AWS_"):
            monkeypatch.delenv(key)
    for key, value in environment(svc).items():
        monkeypatch.setenv(key, value)
    return cls(_env_file=None)


def ports(svc: dict[str, Any], protocol: str = "tcp") -> set[tuple[int, int]]:
    """(published, target) of a service, long or short syntax."""
    out = set()
    for entry in svc.get("ports") or []:
        if isinstance(entry, dict):
            if entry.get("protocol", "tcp") == protocol:
                out.add((int(entry["published"]), int(entry["target"])))
            continue
        spec, _, proto = str(entry).partition("/")
        if (proto or "tcp") != protocol:
            continue
        published, target = spec.rsplit(":", 2)[-2:]
        p0, _, p1 = published.partition("-")
        t0, _, t1 = target.partition("-")
        for p, t in zip(
            range(int(p0), int(p1 or p0) + 1), range(int(t0), int(t1 or t0) + 1), strict=True
        ):
            out.add((p, t))
    return out


# -- the file resolves, and only with every secret given ---------------------------------


def test_config_resolves_with_the_required_variables(config: dict[str, Any]) -> None:
    assert set(config["services"]) == set(LONG_RUNNING) | set(ONE_SHOT)


@pytest.mark.parametrize("name", sorted(REQUIRED))
def test_a_missing_variable_stops_compose_naming_it(name: str) -> None:
    run = docker_compose("config", env=compose_env(**{name: None}))
    assert run.returncode != 0
    assert f"set {name}" in run.stderr, run.stderr


def test_no_secret_has_a_default_in_the_file() -> None:
    text = COMPOSE.read_text()
    for name in SECRETS:
        uses = re.findall(r"\$\{" + name + r"([^}]*)\}", text)
        assert uses, name
        assert all(u.startswith(":?") for u in uses), f"{name} must be ${{{name}:?...}}: {uses}"
    assert not re.search(r"(PASSWORD|SECRET)[A-Z_]*:\s+[^$\s{]", text.replace("_FILE:", ""))
    assert not (ROOT / ".env").exists()
    example = ROOT / ".env.example"
    if example.exists():  # names every variable, with no real value
        keys = dict(line.split("=", 1) for line in example.read_text().splitlines() if "=" in line)
        assert set(REQUIRED) <= set(keys)
        assert all(keys[name] == "" for name in SECRETS)


# -- the services' environment is their settings -----------------------------------------


def test_every_telemed_variable_is_a_setting_of_its_service(
    services: dict[str, dict[str, Any]],
) -> None:
    for name in DIRECT:
        assert f'os.environ.get("{name}")' in DIRECT[name].read_text()
    checked = 0
    for name, svc in services.items():
        cls = settings_class(svc)
        telemed_vars = {k for k in environment(svc) if k.startswith("TELEMED_")}
        if cls is None:
            assert not telemed_vars, f"{name} is no telemed service: {telemed_vars}"
            continue
        unknown = telemed_vars - env_names(cls) - set(DIRECT)
        assert not unknown, f"{name}: {sorted(unknown)} are not settings of {cls.__name__}"
        checked += 1
    assert checked == 5


def test_every_setting_loads_and_none_is_left_unset(
    services: dict[str, dict[str, Any]], monkeypatch: pytest.MonkeyPatch
) -> None:
    for name, svc in services.items():
        cls = settings_class(svc)
        if cls is None:
            continue
        required = [f for f, info in cls.model_fields.items() if info.is_required()]
        with monkeypatch.context() as m:
            settings = load_settings(cls, svc, m)  # raises on a value the service refuses
        for field in required:
            assert getattr(settings, field) is not None, f"{name}: {field} is required"
        if "--workdir" not in " ".join(" ".join(c) for c in telemed_commands(svc)):
            assert "TELEMED_WORKDIR" in environment(svc), name


@pytest.mark.parametrize("service", ["migrate", "admin", "file-server", "robot-enrol", "robot"])
def test_command_options_exist(service: str, services: dict[str, dict[str, Any]]) -> None:
    commands = list(telemed_commands(services[service]))
    assert commands, service
    for argv in commands:
        first_option = next((i for i, a in enumerate(argv) if a.startswith("-")), len(argv))
        words = argv[1:first_option]  # the sub-command (and its arguments)
        help_run = run_telemed(*words, "--help")
        assert help_run.returncode == 0, help_run.stderr
        for opt in (a for a in argv if a.startswith("--")):
            assert opt in help_run.stdout, f"{opt} is not an option of telemed {words}"


# -- ports, health checks, one-shots, volumes, images ------------------------------------


def test_ports_agree_with_the_settings(
    services: dict[str, dict[str, Any]], monkeypatch: pytest.MonkeyPatch
) -> None:
    with monkeypatch.context() as m:
        admin = load_settings(AdminSettings, services["admin"], m)
    assert admin.host == "0.0.0.0"  # noqa: S104 (in its container)
    assert ports(services["admin"]) == {(admin.port, admin.port)}

    with monkeypatch.context() as m:
        server = load_settings(FileServerSettings, services["file-server"], m)
    assert server.host == "0.0.0.0" and server.media_host == "0.0.0.0"  # noqa: S104
    assert ports(services["file-server"]) == {(server.port, server.port)}
    media = range(server.media_first_port, server.media_last_port + 1)
    assert ports(services["file-server"], "udp") == {(p, p) for p in media}
    assert server.media_announce == f"{REQUIRED['PUBLIC_HOST']}:{media.start}-{media.stop - 1}"

    # The URLs others are given name these ports (and, for robots, the certificate's names).
    migrate_script = argv_of(services["migrate"])[-1]
    enrol = next(telemed_commands(services["robot-enrol"]))
    for option, service, port in (
        ("--admin-url", "admin", admin.port),
        ("--server-url", "file-server", server.port),
    ):
        url = urlsplit(enrol[enrol.index(option) + 1])
        assert (url.scheme, url.hostname, url.port) == ("https", service, port)
        assert f" {service} " in migrate_script  # a name in the local CA's certificate
    served = next(telemed_commands(services["file-server"]))
    physicians = urlsplit(served[served.index("--admin-url") + 1])
    assert (physicians.hostname, physicians.port) == (REQUIRED["PUBLIC_HOST"], admin.port)
    assert REQUIRED["PUBLIC_HOST"] in migrate_script

    with monkeypatch.context() as m:
        robot = load_settings(RobotSettings, services["robot"], m)
    assert robot.health is not None
    assert f":{robot.health.rsplit(':', 1)[1]}/health" in str(services["robot"]["healthcheck"])


def test_storage_is_the_s3_bucket(services: dict[str, dict[str, Any]]) -> None:
    env = environment(services["file-server"])
    url = urlsplit(env["TELEMED_SERVER_STORAGE_URL"])
    assert url.scheme == "s3"
    assert parse_qs(url.query)["endpoint"] == ["http://minio:9000"]
    assert f"store/{url.netloc}" in str(services["bucket"]["command"])  # the bucket it makes
    minio = environment(services["minio"])
    assert env["AWS_ACCESS_KEY_ID"] == minio["MINIO_ROOT_USER"]
    assert env["AWS_SECRET_ACCESS_KEY"] == minio["MINIO_ROOT_PASSWORD"]


def test_database_url_names_the_database_service(services: dict[str, dict[str, Any]]) -> None:
    db = environment(services["db"])
    assert services["db"]["image"] == "postgres:15"  # the image's pg_dump is 15 (bookworm)
    for name in ("migrate", "admin", "file-server", "robot-enrol"):
        url = urlsplit(environment(services[name])["TELEMED_DATABASE_URL"])
        assert url.scheme == "postgresql+asyncpg" and (url.hostname, url.port) == ("db", 5432)
        assert url.username == db["POSTGRES_USER"] and url.path == "/" + db["POSTGRES_DB"]
        assert url.password == db["POSTGRES_PASSWORD"] == REQUIRED["POSTGRES_PASSWORD"]


def test_long_running_services_have_health_checks(services: dict[str, dict[str, Any]]) -> None:
    for name in LONG_RUNNING:
        svc = services[name]
        check = svc.get("healthcheck") or {}
        assert check.get("test") and not check.get("disable"), f"{name} has no health check"
        assert svc.get("restart") == "unless-stopped", name
    assert "pg_isready" in str(services["db"]["healthcheck"]["test"])
    for name, port in (("admin", 8443), ("file-server", 8444)):
        assert f"https://127.0.0.1:{port}/health" in str(services[name]["healthcheck"]["test"])
    # ... and those routes exist.
    from admin.api.routes.health import router

    assert "/health" in {getattr(r, "path", None) for r in router.routes}
    assert '@app.get("/health"' in (ROOT / "file_server" / "app.py").read_text()
    assert '"/health"' in (ROOT / "robot_client" / "health.py").read_text()


def test_migration_is_one_shot_and_the_services_wait_for_it(
    services: dict[str, dict[str, Any]],
) -> None:
    for name in ONE_SHOT:
        svc = services[name]
        assert svc.get("restart") == "no" and "healthcheck" not in svc and not svc.get("ports")
    assert ["telemed", "admin", "init", "--workdir", "/var/lib/telemed"] in list(
        telemed_commands(services["migrate"])
    )
    waits = {
        "migrate": {"db": "service_healthy"},
        "bucket": {"minio": "service_healthy"},
        "admin": {"migrate": "service_completed_successfully"},
        "file-server": {
            "migrate": "service_completed_successfully",
            "bucket": "service_completed_successfully",
        },
        "robot-enrol": {"migrate": "service_completed_successfully"},
        "robot": {
            "robot-enrol": "service_completed_successfully",
            "admin": "service_healthy",
            "file-server": "service_healthy",
        },
    }
    for name, svc in services.items():
        deps = {d: c["condition"] for d, c in (svc.get("depends_on") or {}).items()}
        assert deps == waits.get(name, {}), name
    for name in ("robot", "robot-enrol"):
        assert services[name]["profiles"] == ["sim"]
    assert all(
        "profiles" not in s for n, s in services.items() if n not in ("robot", "robot-enrol")
    )


def test_volumes_are_named(config: dict[str, Any]) -> None:
    declared = set(config["volumes"])
    used = set()
    for name, svc in config["services"].items():
        for vol in svc.get("volumes") or []:
            source = vol["source"] if isinstance(vol, dict) else vol.split(":")[0]
            kind = vol.get("type", "volume") if isinstance(vol, dict) else "volume"
            assert kind == "volume" and source in declared, f"{name}: {vol} is not a named volume"
            used.add(source)
    assert used == declared == {"db-data", "s3-data", "hospital-data", "robot-data"}


def test_one_image_for_the_telemed_services(services: dict[str, dict[str, Any]]) -> None:
    ours = {n for n, s in services.items() if settings_class(s) is not None}
    assert ours == {"migrate", "admin", "file-server", "robot-enrol", "robot"}
    assert {services[n]["image"] for n in ours} == {"telemed:local"}
    assert all(Path(services[n]["build"]["context"]) == ROOT for n in ours)
    assert all(services[n].get("init") is True for n in ours)


COMPILER = re.compile(
    r"^(build-essential|gcc|g\+\+|cpp|clang|make|cmake|gfortran)(-[\d.]+)?$|-dev$"
)


def apt_packages(stage: str) -> set[str]:
    """The packages a stage's ``apt-get install`` commands name."""
    text = stage.replace("\\\n", " ")
    packages = set()
    for args in re.findall(r"apt-get install ([^&\n]*)", text):
        packages |= {w for w in args.split() if not w.startswith("-")}
    return packages


def dockerfile_stages() -> list[str]:
    text = (ROOT / "Dockerfile").read_text()
    return re.split(r"^FROM ", text, flags=re.M)[1:]


def test_dockerfile_is_multi_stage_without_compilers_at_the_end() -> None:
    stages = dockerfile_stages()
    assert len(stages) == 2 and " AS builder" in stages[0].splitlines()[0]
    assert "build-essential" in apt_packages(stages[0])
    final = stages[-1]
    packages = apt_packages(final)
    compilers = {p for p in packages if COMPILER.match(p)}
    assert not compilers, f"the final image installs {sorted(compilers)}"
    assert "postgresql-client" in packages  # pg_dump / pg_restore for the backups
    assert not re.search(r"\bpip3? install\b", final)  # the builder's environment, copied
    assert "COPY --from=builder /opt/telemed /opt/telemed" in final
    user = re.findall(r"^USER (\S+)$", final, re.M)
    assert user and user[-1] not in ("root", "0")
    assert "--uid 10001" in final
    assert re.search(r"^HEALTHCHECK .*\n.*https://127\.0\.0\.1:8443/health", final, re.M)
    cmd = re.search(r"^CMD (\[.*\])$", final, re.M)
    assert cmd is not None and '"--port", "8443"' in cmd.group(1)


def test_dockerfile_warms_the_numba_cache_as_the_service_user() -> None:
    final = dockerfile_stages()[-1]
    cache = re.search(r"NUMBA_CACHE_DIR=(\S+)", final)
    assert cache is not None
    owned = f"install -d -o telemed -g telemed -m 0755 {cache.group(1)}"
    assert owned in final
    warm = final.index("RUN python - <<'PY'")
    assert final.index(owned) < final.index("USER telemed") < warm
    script = final[warm:].split("\nPY\n", 1)[0]
    for kernel_user in ("lossless", "CompositeEncoder", "x264", "deinterlace"):
        assert kernel_user in script
