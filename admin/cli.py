"""``telemed admin``: initialise, serve, verify the audit trail, and script the records.

Scripting commands sign in as ``--user`` (default ``admin``) with the password in
``TELEMED_ADMIN_PASSWORD`` and print JSON on standard output.
"""

from __future__ import annotations

import asyncio
import json
import os
import secrets
import ssl
import sys
from collections.abc import Awaitable, Callable
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any
from urllib.parse import urlsplit

import typer

from admin.client import AdminClient, connect
from admin.config import AdminSettings
from shared.db import Role
from shared.errors import AuditChainError, ConfigurationError, InputError

app = typer.Typer(
    help="The admin service: users, robots, patients, schedules.", no_args_is_help=True
)
audit_app = typer.Typer(help="The tamper-evident audit trail.", no_args_is_help=True)
user_app = typer.Typer(help="Staff accounts.", no_args_is_help=True)
robot_app = typer.Typer(help="Robots.", no_args_is_help=True)
patient_app = typer.Typer(help="Patients.", no_args_is_help=True)
schedule_app = typer.Typer(help="Robot bookings.", no_args_is_help=True)
visit_app = typer.Typer(help="Visits and their measurements.", no_args_is_help=True)
oncall_app = typer.Typer(
    help="The on-call roster (who answers unscheduled encounters).", no_args_is_help=True
)
for sub, name in (
    (audit_app, "audit"),
    (user_app, "user"),
    (robot_app, "robot"),
    (patient_app, "patient"),
    (schedule_app, "schedule"),
    (visit_app, "visit"),
    (oncall_app, "oncall"),
):
    app.add_typer(sub, name=name)

Workdir = Annotated[Path, typer.Option(help="embedded data folder", envvar="TELEMED_WORKDIR")]
Url = Annotated[str | None, typer.Option(help="a running service (default: in-process)")]
User = Annotated[str, typer.Option("--user", help="admin account to sign in as")]
DEFAULT_WORKDIR = Path("telemed-data")
RobotId = Annotated[str, typer.Option("--robot", help="robot id")]
PatientId = Annotated[str, typer.Option("--patient", help="patient id")]
PhysicianId = Annotated[str, typer.Option("--physician", help="physician's user id")]
NurseId = Annotated[str, typer.Option("--nurse", help="nurse's user id")]
#: Where a robot reaches the services unless ``robot add`` is told otherwise.
DEFAULT_ADMIN_URL = "https://127.0.0.1:8443"
DEFAULT_SERVER_URL = "https://127.0.0.1:8444"


def _who(robot: str, patient: str, physician: str, nurse: str) -> dict[str, str]:
    """The people and robot of a booking or a visit, as the API names them."""
    return {
        "robot_id": robot,
        "patient_id": patient,
        "practitioner_id": physician,
        "nurse_id": nurse,
    }


def _settings(workdir: Path, **overrides: Any) -> AdminSettings:
    return AdminSettings(workdir=workdir, **{k: v for k, v in overrides.items() if v is not None})


def _print(obj: Any) -> None:
    print(json.dumps(obj, indent=2, default=str))


@app.command()
def init(
    workdir: Workdir = DEFAULT_WORKDIR,
    username: Annotated[str, typer.Option(help="first admin's username")] = "admin",
) -> None:
    """Create the database, keys, TLS material and the first admin (never prompts)."""
    from admin.setup import initialise, prepare_workdir

    password = os.environ.get("TELEMED_ADMIN_PASSWORD")
    generated = password is None
    if generated:
        password = secrets.token_urlsafe(18)
    assert password is not None
    prepare_workdir(_settings(workdir))  # umask 0o077, workdir 0700, warns when wider
    created = asyncio.run(initialise(_settings(workdir), username, password))
    result: dict[str, Any] = {
        "workdir": str(workdir.resolve()),
        "admin": username,
        "admin_created": created,
    }
    if created and generated:
        result["admin_password"] = password  # printed once; stored only as an argon2 hash
    _print(result)


@app.command()
def serve(
    workdir: Workdir = DEFAULT_WORKDIR,
    host: Annotated[str | None, typer.Option(help="listen address")] = None,
    port: Annotated[int | None, typer.Option(help="listen port")] = None,
    tls: Annotated[bool | None, typer.Option("--tls/--no-tls", help="serve HTTPS")] = None,
    workers: Annotated[int, typer.Option(min=1, max=64, help="worker processes")] = 1,
) -> None:
    """Serve the admin API (HTTPS with the local CA unless certificates are configured)."""
    import logging

    import uvicorn

    from admin.app import create_app
    from admin.setup import prepare_workdir
    from shared.security.tls import ensure_local_tls

    settings = _settings(workdir, host=host, port=port, tls=tls)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    prepare_workdir(settings)  # umask 0o077, workdir 0700, warns when wider
    certfile = keyfile = None
    if settings.tls:
        if settings.tls_cert_file and settings.tls_key_file:
            certfile, keyfile = str(settings.tls_cert_file), str(settings.tls_key_file)
        else:
            files = ensure_local_tls(settings.tls_dir, (settings.host,))
            certfile, keyfile = str(files.cert), str(files.key)
    # The file server sends physicians here for sign-in unless told otherwise.
    scheme = "https" if settings.tls else "http"
    _record_url(settings.workdir, f"{scheme}://{settings.host}:{settings.port}")
    # Workers are separate processes: they rebuild the settings from the environment.
    os.environ["TELEMED_WORKDIR"] = str(settings.workdir)
    os.environ["TELEMED_ADMIN_TLS"] = str(settings.tls).lower()
    config = uvicorn.Config(
        "admin.app:create_app" if workers > 1 else create_app(settings),
        factory=workers > 1,
        workers=workers,
        host=settings.host,
        port=settings.port,
        log_level="info",
        access_log=False,
        ssl_certfile=certfile,
        ssl_keyfile=keyfile,
        # TLS 1.2 or later (the factory), AEAD suites only: TLS 1.3's are all AEAD, and of
        # TLS 1.2's only ECDHE with AES-GCM or ChaCha20-Poly1305 are offered (no CBC).
        ssl_ciphers=TLS12_CIPHERS if settings.tls else None,
        ssl_context_factory=_tls_context if settings.tls else None,
        # Slow connections: deadlines for request heads and bodies (uvicorn has none), an
        # idle timeout, a cap on the request head, and at most so many connections.
        http="shared.api.limits:GuardedH11Protocol",
        timeout_keep_alive=settings.keep_alive_s,
        h11_max_incomplete_event_size=settings.max_header_bytes,
        limit_concurrency=settings.limit_concurrency,
    )
    # Read by GuardedH11Protocol in each worker (the config travels to them whole).
    vars(config).update(
        header_timeout_s=settings.header_timeout_s, body_timeout_s=settings.body_timeout_s
    )
    _run_uvicorn(config)


#: The TLS 1.2 cipher suites ``admin serve`` offers (OpenSSL names): AEAD, forward secret.
TLS12_CIPHERS = "ECDHE+AESGCM:ECDHE+CHACHA20"


def _tls_context(config: Any, default: Callable[[], ssl.SSLContext]) -> ssl.SSLContext:
    """uvicorn's server context (certificate, ``TLS12_CIPHERS``), at least TLS 1.2."""
    context = default()
    context.minimum_version = ssl.TLSVersion.TLSv1_2
    return context


def _run_uvicorn(config: Any) -> None:
    """What ``uvicorn.run`` does with its arguments, for a ``Config`` built here."""
    import uvicorn
    from uvicorn.supervisors import Multiprocess

    server = uvicorn.Server(config=config)
    try:
        if config.workers > 1:
            Multiprocess(config, sockets=[config.bind_socket()]).run()
        else:
            config.load_app()
            server.run()
    except KeyboardInterrupt:
        pass
    if not server.started and config.workers == 1:
        sys.exit(3)  # uvicorn's STARTUP_FAILURE


def _record_url(workdir: Path, url: str) -> None:
    """Write the admin service's URL to ``WORKDIR/admin-url`` (``telemed server serve`` reads
    it when no ``--admin-url`` is given)."""
    try:
        (workdir / "admin-url").write_text(url + "\n")
    except OSError as exc:
        raise ConfigurationError(f"cannot write {workdir / 'admin-url'}: {exc.strerror}") from None


def _expected_head(value: str | None) -> Any:
    if value is None:
        return None
    from shared.security.checkpoint import parse_expected_head

    try:
        return parse_expected_head(value)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--expect-head") from None


HeadLog = Annotated[
    Path | None,
    typer.Option(help="the head log (default: TELEMED_AUDIT_HEAD_LOG, or beside the database)"),
]


@audit_app.command("verify")
def audit_verify(
    workdir: Workdir = DEFAULT_WORKDIR,
    expect_head: Annotated[
        str | None,
        typer.Option(
            metavar="SEQ:MAC",
            help="a head kept from an earlier verify (head_seq:head_mac): it must still be "
            "in the chain, with that MAC",
        ),
    ] = None,
    head_log: HeadLog = None,
    checkpoint_public_key: Annotated[
        Path | None,
        typer.Option(
            help="verify checkpoints with this Ed25519 public key "
            "(default: TELEMED_AUDIT_CHECKPOINT_PUBLIC_KEY, or beside the checkpoint key)"
        ),
    ] = None,
    max_checkpoint_age: Annotated[
        float | None,
        typer.Option(min=0, metavar="SECONDS", help="require a verified checkpoint this recent"),
    ] = None,
) -> None:
    """Check the whole audit chain, and against the heads kept outside the database (head
    log, signed checkpoints, --expect-head); exit status 3 when it was tampered with."""
    from admin.setup import verify_audit_trail

    checked = asyncio.run(
        verify_audit_trail(
            _settings(workdir),
            expect_head=_expected_head(expect_head),
            head_log=head_log,
            public_key=checkpoint_public_key,
            max_checkpoint_age_s=max_checkpoint_age,
        )
    )
    report = checked.report
    _print(
        {
            "ok": report.ok,
            "entries": report.entries,
            "head_seq": report.head_seq,
            "head_mac": report.head_mac,
            "problems": report.problems,
            "anchors": checked.anchors,
        }
    )
    if not report.ok:
        raise AuditChainError(f"audit trail broken: {len(report.problems)} problem(s)")


@audit_app.command("checkpoint")
def audit_checkpoint(
    workdir: Workdir = DEFAULT_WORKDIR,
    checkpoint_key: Annotated[
        Path | None,
        typer.Option(
            help="the Ed25519 signing key (default: TELEMED_AUDIT_CHECKPOINT_KEY, or "
            "keys/audit-checkpoint.pem)"
        ),
    ] = None,
    head_log: HeadLog = None,
) -> None:
    """Verify the chain, then append a signed checkpoint of its head to the head log (run
    from cron by the account that alone holds the checkpoint key); exit 3, signing
    nothing, when the chain is broken."""
    from admin.setup import make_checkpoint

    checked, record = asyncio.run(
        make_checkpoint(_settings(workdir), checkpoint_key=checkpoint_key, head_log=head_log)
    )
    if record is None:
        report = checked.report
        _print({"ok": report.ok, "entries": report.entries, "problems": report.problems})
        raise AuditChainError(
            f"audit trail broken: {len(report.problems)} problem(s); no checkpoint signed"
            if report.problems
            else "the audit trail is empty; no checkpoint signed"
        )
    _print(record)


@audit_app.command("service-role")
def audit_service_role(
    role: Annotated[str, typer.Argument(help="the services' login role (exists already)")],
    schema: Annotated[str, typer.Option(help="the tables' schema")] = "public",
) -> None:
    """Print the SQL that gives the services' PostgreSQL role what they need and no more
    (no DDL, append-only tables read and appended only); run it as the tables' owner after
    every migration."""
    from shared.db.audit import service_role_grants

    try:
        statements = service_role_grants(role, schema)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    print("\n".join(f"{s};" for s in statements))


def _call(
    workdir: Path, url: str | None, user: str, action: Callable[[AdminClient], Awaitable[Any]]
) -> Any:
    """Sign in as ``user`` (password from ``TELEMED_ADMIN_PASSWORD``) and run ``action``.

    Parameters
    ----------
    workdir : Path
        The embedded data folder (its ``tls/ca.pem`` is trusted for ``url``).
    url : str or None
        A running service, or ``None`` for the in-process one on ``workdir``.
    user : str
        The account to sign in as.
    action : callable
        What to do with the signed-in client.

    Returns
    -------
    Any
        What ``action`` returned (the API's JSON).
    """
    password = os.environ.get("TELEMED_ADMIN_PASSWORD")
    if not password:
        raise ConfigurationError("set TELEMED_ADMIN_PASSWORD to the admin's password")

    async def go() -> Any:
        ca = _settings(workdir).tls_dir / "ca.pem"
        async with connect(workdir, url, ca if ca.exists() else None) as client:
            await client.login(user, password)
            return await action(client)

    return asyncio.run(go())


def _run(
    workdir: Path, url: str | None, user: str, action: Callable[[AdminClient], Awaitable[Any]]
) -> None:
    """:func:`_call`, printing the result as JSON."""
    _print(_call(workdir, url, user, action))


@user_app.command("add")
def user_add(
    username: str,
    role: Annotated[Role, typer.Option(help="admin, physician or nurse")],
    name: Annotated[str, typer.Option(help="display name")],
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    """Create an account; its password comes from TELEMED_NEW_PASSWORD or is generated."""
    new_password = os.environ.get("TELEMED_NEW_PASSWORD") or secrets.token_urlsafe(18)

    async def act(c: AdminClient) -> Any:
        out = await c.call(
            "POST",
            "/users",
            json={
                "username": username,
                "role": role.value,
                "display_name": name,
                "password": new_password,
            },
        )
        if "TELEMED_NEW_PASSWORD" not in os.environ:
            out["password"] = new_password
        return out

    _run(workdir, url, user, act)


@user_app.command("list")
def user_list(
    role: Annotated[Role | None, typer.Option()] = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    params = {"role": role.value} if role else {}
    _run(workdir, url, user, lambda c: c.call("GET", "/users", params=params))


@user_app.command("deactivate")
def user_deactivate(
    user_id: str, workdir: Workdir = DEFAULT_WORKDIR, url: Url = None, user: User = "admin"
) -> None:
    _run(workdir, url, user, lambda c: c.call("PATCH", f"/users/{user_id}", json={"active": False}))


def _service_url(option: str, value: str) -> str:
    """``value`` if it is an absolute http(s) URL; otherwise an :class:`InputError`."""
    parts = urlsplit(value)
    if parts.scheme not in ("https", "http") or not parts.netloc:
        raise InputError(f"{option} must be an https:// (or http://) URL, not {value!r}")
    return value


def _reserve_credentials_file(path: Path) -> int:
    """Create ``path`` (mode 0600, never an existing file) and return its descriptor.

    Raises
    ------
    InputError
        The file exists already, or cannot be created.
    """
    try:
        fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o600)
    except FileExistsError:
        raise InputError(f"{path} exists already; not overwriting credentials") from None
    except OSError as exc:
        raise InputError(f"cannot create {path}: {exc.strerror}") from None
    os.fchmod(fd, 0o600)  # whatever the umask
    return fd


def _write_credentials(fd: int, path: Path, credentials: dict[str, str]) -> None:
    """Write ``credentials`` as JSON to ``fd`` (the new file ``path``), durably; close ``fd``.

    A failed write removes ``path`` rather than leave half a credentials file.
    """
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as out:
            json.dump(credentials, out, indent=2)
            out.write("\n")
            out.flush()
            os.fsync(out.fileno())
    except OSError as exc:
        path.unlink(missing_ok=True)
        raise InputError(f"cannot write {path}: {exc.strerror}") from None


@robot_app.command("add")
def robot_add(
    serial_number: str,
    name: Annotated[str, typer.Option(help="display name")],
    location: Annotated[str | None, typer.Option()] = None,
    credentials_out: Annotated[
        Path | None,
        typer.Option(
            "--credentials-out",
            help="also write the robot's credentials file here (JSON, mode 0600, new file)",
        ),
    ] = None,
    admin_url: Annotated[
        str, typer.Option(help="the admin service, as the robot reaches it (credentials file)")
    ] = DEFAULT_ADMIN_URL,
    server_url: Annotated[
        str, typer.Option(help="the file server, as the robot reaches it (credentials file)")
    ] = DEFAULT_SERVER_URL,
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    """Enrol a robot; prints its client secret and device key once.

    With ``--credentials-out FILE`` the robot's credentials file is written too: JSON with
    ``robot_id``, ``serial_number``, ``client_secret``, ``device_key_hex``, ``ca_pem`` (the
    CA in ``WORKDIR/tls/ca.pem`` that signed the services' certificate), ``admin_url`` and
    ``server_url``. The file is created with mode 0600 and never overwritten; it is claimed
    before the robot is enrolled, so a refusal enrols nothing.
    """
    body = {"serial_number": serial_number, "display_name": name, "location": location}
    if credentials_out is None:

        async def enrol(c: AdminClient) -> Any:
            shown = await c.call("POST", "/robots", json=body)
            return {"id": shown["robot"]["id"], **shown}

        _run(workdir, url, user, enrol)
        return
    urls = {
        "admin_url": _service_url("--admin-url", admin_url),
        "server_url": _service_url("--server-url", server_url),
    }
    ca_file = _settings(workdir).tls_dir / "ca.pem"
    try:
        ca_pem = ca_file.read_text(encoding="ascii")
    except OSError as exc:
        raise ConfigurationError(f"cannot read the CA {ca_file}: {exc.strerror}") from None
    except UnicodeDecodeError:
        ca_pem = ""
    if "-----BEGIN CERTIFICATE-----" not in ca_pem:
        raise ConfigurationError(f"{ca_file} is not a PEM certificate")
    fd = _reserve_credentials_file(credentials_out)
    try:
        enrolled = _call(workdir, url, user, lambda c: c.call("POST", "/robots", json=body))
    except BaseException:
        os.close(fd)
        credentials_out.unlink(missing_ok=True)
        raise
    # the secrets go to the file only; the terminal shows which robot it was
    _print({"id": enrolled["robot"]["id"], "robot": enrolled["robot"],
            "credentials_file": str(credentials_out)})  # fmt: skip
    _write_credentials(
        fd,
        credentials_out,
        {
            "robot_id": str(enrolled["robot"]["id"]),
            "serial_number": str(enrolled["robot"]["serial_number"]),
            "client_secret": str(enrolled["client_secret"]),
            "device_key_hex": str(enrolled["device_key_hex"]),
            "ca_pem": ca_pem,
            **urls,
        },
    )


@robot_app.command("list")
def robot_list(workdir: Workdir = DEFAULT_WORKDIR, url: Url = None, user: User = "admin") -> None:
    _run(workdir, url, user, lambda c: c.call("GET", "/robots"))


@robot_app.command("agenda")
def robot_agenda(
    robot_id: str, workdir: Workdir = DEFAULT_WORKDIR, url: Url = None, user: User = "admin"
) -> None:
    _run(workdir, url, user, lambda c: c.call("GET", f"/robots/{robot_id}/agenda"))


@patient_app.command("add")
def patient_add(
    identifier: str,
    family: Annotated[str, typer.Option(help="family name")],
    given: Annotated[str, typer.Option(help="given name")],
    birth_date: Annotated[str | None, typer.Option(help="YYYY-MM-DD")] = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    body = {
        "identifier": identifier,
        "family_name": family,
        "given_name": given,
        "birth_date": birth_date,
    }
    _run(workdir, url, user, lambda c: c.call("POST", "/patients", json=body))


@patient_app.command("list")
def patient_list(workdir: Workdir = DEFAULT_WORKDIR, url: Url = None, user: User = "admin") -> None:
    _run(workdir, url, user, lambda c: c.call("GET", "/patients"))


@patient_app.command("assign")
def patient_assign(
    patient_id: str,
    practitioner_id: str,
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    """Put a physician on a patient's care team."""
    _run(
        workdir,
        url,
        user,
        lambda c: c.call(
            "POST", f"/patients/{patient_id}/care-team", json={"practitioner_id": practitioner_id}
        ),
    )


@patient_app.command("merge")
def patient_merge(
    unknown_id: str,
    target_id: str,
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    """Merge a patient registered as unknown into the identified patient's record (the
    unknown one stays as a tombstone naming it)."""
    _run(
        workdir,
        url,
        user,
        lambda c: c.call("POST", f"/patients/{unknown_id}/merge", json={"target_id": target_id}),
    )


#: Times as the booking commands take them.
TIME_FORMATS = ["%Y-%m-%dT%H:%M:%S%z"]


@oncall_app.command("set")
def oncall_set(
    user_id: Annotated[str, typer.Argument(help="a physician's or nurse's user id")],
    until: Annotated[
        datetime, typer.Option("--until", help="end, with offset (RFC 3339)", formats=TIME_FORMATS)
    ],
    since: Annotated[
        datetime | None,
        typer.Option("--from", help="start, with offset (default: now)", formats=TIME_FORMATS),
    ] = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    """Put a physician or nurse on call from --from (default now) until --until."""
    from datetime import UTC

    start = since if since is not None else datetime.now(UTC)
    body = {"user_id": user_id, "starts_at": start.isoformat(), "ends_at": until.isoformat()}
    _run(workdir, url, user, lambda c: c.call("POST", "/on-call", json=body))


@oncall_app.command("list")
def oncall_list(
    at: Annotated[
        datetime | None,
        typer.Option(help="only the shifts covering this instant", formats=TIME_FORMATS),
    ] = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    """The roster in time order."""
    params = {"at": at.isoformat()} if at else {}
    _run(workdir, url, user, lambda c: c.call("GET", "/on-call", params=params))


@oncall_app.command("remove")
def oncall_remove(
    shift_id: str, workdir: Workdir = DEFAULT_WORKDIR, url: Url = None, user: User = "admin"
) -> None:
    """Take a shift off the roster."""

    async def act(c: AdminClient) -> Any:
        await c.call("DELETE", f"/on-call/{shift_id}")
        return {"removed": shift_id}

    _run(workdir, url, user, act)


@schedule_app.command("add")
def schedule_add(
    robot: RobotId,
    patient: PatientId,
    physician: PhysicianId,
    nurse: NurseId,
    start: Annotated[
        datetime,
        typer.Option(help="start, with offset (RFC 3339)", formats=["%Y-%m-%dT%H:%M:%S%z"]),
    ],
    end: Annotated[
        datetime, typer.Option(help="end, with offset (RFC 3339)", formats=["%Y-%m-%dT%H:%M:%S%z"])
    ],
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    """Book a robot for a visit (refused when the robot is booked then)."""
    body = {
        **_who(robot, patient, physician, nurse),
        "starts_at": start.isoformat(),
        "ends_at": end.isoformat(),
    }
    _run(workdir, url, user, lambda c: c.call("POST", "/appointments", json=body))


@schedule_app.command("list")
def schedule_list(
    robot: Annotated[str | None, typer.Option(help="robot id")] = None,
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    params = {"robot_id": robot} if robot else {}
    _run(workdir, url, user, lambda c: c.call("GET", "/appointments", params=params))


@visit_app.command("add")
def visit_add(
    robot: RobotId,
    patient: PatientId,
    physician: PhysicianId,
    nurse: NurseId,
    start: Annotated[str, typer.Option(help="RFC 3339 start")],
    appointment: Annotated[str | None, typer.Option(help="the booking it fulfils")] = None,
    status: Annotated[str, typer.Option(help="planned, in-progress, completed ...")] = "planned",
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    """Record a visit (admin)."""
    body = {
        **_who(robot, patient, physician, nurse),
        "period_start": start,
        "status": status,
        "appointment_id": appointment,
    }
    _run(workdir, url, user, lambda c: c.call("POST", "/visits", json=body))


@visit_app.command("wound-add")
def visit_wound_add(
    visit_id: str,
    report: Annotated[Path, typer.Argument(help="`telemed wound report --out-json` output")],
    measured_at: Annotated[str, typer.Option(help="RFC 3339 time of the views")],
    workdir: Workdir = DEFAULT_WORKDIR,
    url: Url = None,
    user: User = "admin",
) -> None:
    """Store a wound report as the visit's wound measurement (physician or nurse)."""
    from shared.wound.records import measurement

    try:
        data = json.loads(report.read_text())
        when = datetime.fromisoformat(measured_at)
    except OSError as exc:
        raise InputError(f"cannot read {report}: {exc.strerror}") from None
    except ValueError as exc:
        raise InputError(f"bad report or time: {exc}") from None
    body = measurement(data, when)
    _run(
        workdir,
        url,
        user,
        lambda c: c.call("POST", f"/visits/{visit_id}/wound-measurements", json=body),
    )


@visit_app.command("wound-list")
def visit_wound_list(
    visit_id: str, workdir: Workdir = DEFAULT_WORKDIR, url: Url = None, user: User = "admin"
) -> None:
    """The visit's wound measurements, oldest first."""
    _run(workdir, url, user, lambda c: c.call("GET", f"/visits/{visit_id}/wound-measurements"))


def main() -> None:
    """``python -m admin``: the ``admin`` command group alone."""
    from shared.cli import main as root_main

    root_main(["admin", *sys.argv[1:]])
