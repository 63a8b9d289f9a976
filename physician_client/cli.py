"""``telemed physician``: sign in to hospitals, list patients and visits, read and compare
visits, export a decoded frame, write comments, open the viewer.

::

    telemed physician login --url URL --user NAME [--ca-file PEM] [--hospital NAME]
    telemed physician patients [--hospital NAME | --all]
    telemed physician visits [PATIENT_ID] [--hospital NAME]
    telemed physician show VISIT_ID [--hospital NAME]
    telemed physician compare VISIT_ID [PREVIOUS_ID] [--hospital NAME]
    telemed physician export VISIT_ID --camera N OUT.mp4 [--hospital NAME]
    telemed physician frame VISIT_ID --camera N --index K OUT [--mask-out MASK.png]
                            [--hospital NAME]
    telemed physician comments VISIT_ID [--hospital NAME]
    telemed physician comment VISIT_ID TEXT [--hospital NAME]      (TEXT "-": standard input)
    telemed physician view [--hospital NAME] [--port P] [--no-browser]
    telemed physician download VISIT_ID DIR [--use-passphrase] [--hospital NAME]
    telemed physician open DIR [--port P] [--no-browser] [--check]
    telemed physician logout [--hospital NAME]

The password comes from ``TELEMED_PASSWORD`` or a prompt, never the command line. Later
commands reuse the saved sign-in (:mod:`physician_client.session`); without ``--hospital``
the one hospital signed in to, or the first. ``login`` without ``--hospital`` renews the
sign-in to the same server, else replaces the one named ``default`` (so signing in to a
moved or restarted server never leaves a stale sign-in first in line). Results are JSON on
standard output; errors are one line on standard error with a non-zero exit status. Exported
frames and videos (``export``: H.264 MP4, written as it arrives, renamed into place once
whole) are plaintext files the physician asked for (the file server audits each export).
``patients --all`` asks every hospital signed in to and lists a hospital that fails under
``errors`` (exit 0 while one answered). ``view`` serves the local viewer
(:mod:`physician_client.viewer`) on 127.0.0.1, prints ``viewer: URL`` and opens the browser.
``download`` copies a visit into DIR encrypted at rest (:mod:`physician_client.download`: the
key in the OS keyring, else from the passphrase in ``TELEMED_DOWNLOAD_PASSPHRASE`` or a
prompt, never the command line); ``open`` verifies it (exit 3 when a file is altered,
missing or extra; 1 for a wrong passphrase) and shows it in the viewer with no hospital.
"""

from __future__ import annotations

import asyncio
import getpass
import json
import os
import sys
import uuid
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Annotated, Any, TypeVar

import typer

from physician_client.client import PhysicianClient, Unreachable, check_url, sign_in
from physician_client.comparison import compare as compare_visits
from physician_client.config import PhysicianSettings
from physician_client.hospitals import Hospitals, with_hospital
from physician_client.session import DEFAULT_HOSPITAL, NotSignedIn, SessionStore
from shared.errors import ConfigurationError, InputError, TelemedError

T = TypeVar("T")

app = typer.Typer(
    name="physician",
    help="The physician's client: sign in to a hospital, read visits, export frames.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)

#: The environment variable holding the password for ``login``.
PASSWORD_ENV = "TELEMED_PASSWORD"  # noqa: S105 - a variable name, not a password
#: The environment variable holding the passphrase of a download (``download``, ``open``).
PASSPHRASE_ENV = "TELEMED_DOWNLOAD_PASSPHRASE"  # noqa: S105 - a variable name

Hospital = Annotated[
    str | None,
    typer.Option(
        "--hospital",
        metavar="NAME",
        help="the saved sign-in to use (default: the only or the first one)",
    ),
]


def _print(obj: Any) -> None:
    print(json.dumps(obj, indent=2, default=str))


def _settings() -> PhysicianSettings:
    return PhysicianSettings()


def _store(settings: PhysicianSettings | None = None) -> SessionStore:
    s = settings or _settings()
    return SessionStore(
        s.resolved_home, use_keyring=s.use_keyring, keyring_timeout_s=s.keyring_timeout_s
    )


def _required(value: T | None, what: str) -> T:
    if value is None or value == "":
        raise InputError(f"{what} is required")
    return value


def _uuid(value: str | None, what: str, kind: str) -> str:
    text = _required(value, what)
    try:
        return str(uuid.UUID(text))
    except ValueError as exc:
        raise InputError(f"{what} must be a {kind} id (a UUID), not {text!r}") from exc


def _visit_id(value: str | None, what: str = "VISIT_ID") -> str:
    return _uuid(value, what, "visit")


def _camera(value: str | None) -> str:
    text = _required(value, "--camera N (1..4)").strip()
    if text.lower().startswith("camera-"):
        text = text[len("camera-") :]
    if text not in ("1", "2", "3", "4"):
        raise InputError(f"--camera must be 1, 2, 3 or 4, not {value!r}")
    return f"camera-{text}"


def _index(value: str | None) -> int:
    text = _required(value, "--index K (a manifest index)").strip()
    if not text.isdigit() or len(text) > 18:
        raise InputError(f"--index must be a manifest frame index (0, 1, ...), not {value!r}")
    return int(text)


def _password() -> str:
    password = os.environ.get(PASSWORD_ENV)
    if password:
        return password
    if not sys.stdin.isatty():
        raise ConfigurationError(f"set {PASSWORD_ENV} or run in a terminal to be asked")
    password = getpass.getpass("Password: ")
    if not password:
        raise InputError("no password given")
    return password


def _download_passphrase(new: bool) -> str:
    """The passphrase of a download: ``TELEMED_DOWNLOAD_PASSPHRASE``, else a prompt (asked
    twice for a new download)."""
    passphrase = os.environ.get(PASSPHRASE_ENV)
    if passphrase:
        return passphrase
    if not sys.stdin.isatty():
        raise ConfigurationError(f"set {PASSPHRASE_ENV} or run in a terminal to be asked")
    passphrase = getpass.getpass("Download passphrase: ")
    if new and passphrase and getpass.getpass("The same again: ") != passphrase:
        raise InputError("the two passphrases differ")
    if not passphrase:
        raise InputError("no passphrase given")
    return passphrase


def _key_source(settings: PhysicianSettings) -> Any:
    """Where download keys come from: the OS keyring (if one answers), else a passphrase."""
    from physician_client.download import KeySource

    backend = _store(settings).keyring_backend()
    return KeySource(backend, _download_passphrase, timeout_s=settings.keyring_timeout_s)


def _read_ca(path: Path | None) -> str | None:
    if path is None:
        return None
    try:
        text = path.read_text(encoding="ascii")
    except (OSError, UnicodeDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or str(exc)
        raise InputError(f"cannot read the CA file {path}: {reason}") from exc
    if "-----BEGIN CERTIFICATE-----" not in text:
        raise InputError(f"the CA file {path} holds no PEM certificate")
    return text


def _write(path: Path, data: bytes) -> None:
    try:
        path.write_bytes(data)
    except OSError as exc:
        raise InputError(f"cannot write {path}: {exc.strerror or exc}") from exc


def _signed_in(hospital: str | None, action: Callable[[PhysicianClient], Awaitable[T]]) -> T:
    """Run ``action`` with the saved sign-in's client; renewed tokens are saved."""
    settings = _settings()
    store = _store(settings)
    session = store.load(hospital)

    async def go() -> T:
        async with PhysicianClient(
            session, on_refresh=store.save, timeout_s=settings.http_timeout_s
        ) as client:
            return await action(client)

    return asyncio.run(go())


#: The longest comment accepted (the admin service's limit is the same order).
MAX_COMMENT_CHARS = 20_000


def _comment_text(text: str | None) -> str:
    body = _required(text, "TEXT (the comment; - reads standard input)")
    if body == "-":
        body = sys.stdin.read()
    body = body.strip()
    if not body:
        raise InputError("the comment is empty")
    if len(body) > MAX_COMMENT_CHARS:
        raise InputError(f"the comment is longer than {MAX_COMMENT_CHARS} characters")
    return body


@app.command()
def login(
    url: Annotated[
        str | None, typer.Option("--url", metavar="URL", help="the hospital's file server")
    ] = None,
    user: Annotated[str | None, typer.Option("--user", metavar="NAME", help="your account")] = None,
    ca_file: Annotated[
        Path | None,
        typer.Option("--ca-file", metavar="PEM", help="the hospital's CA certificate"),
    ] = None,
    hospital: Annotated[
        str | None,
        typer.Option(
            "--hospital",
            metavar="NAME",
            help="a name for this sign-in (default: the one to this server, else 'default')",
        ),
    ] = None,
) -> None:
    """Sign in (password from TELEMED_PASSWORD or a prompt) and save the session."""
    server_url = _required(url, "--url URL (the hospital's file server)")
    username = _required(user, "--user NAME")
    if hospital is not None and not hospital.strip():
        raise InputError("--hospital must not be empty")
    ca_pem = _read_ca(ca_file)
    password = _password()
    settings = _settings()
    store = _store(settings)
    if hospital is None:  # signing in again to a known server renews that sign-in
        hospital = store.find(check_url(server_url)) or DEFAULT_HOSPITAL
    session = asyncio.run(
        sign_in(
            server_url,
            username,
            password,
            ca_pem=ca_pem,
            hospital=hospital,
            timeout_s=settings.http_timeout_s,
        )
    )
    where = store.save(session)
    _print(
        {
            "hospital": session.hospital,
            "server_url": session.server_url,
            "admin_url": session.admin_url,
            "username": session.username,
            "tokens_stored_in": where,
        }
    )


@app.command()
def show(
    visit_id: Annotated[str | None, typer.Argument(metavar="VISIT_ID")] = None,
    hospital: Hospital = None,
) -> None:
    """The visit: its streams, distance, wound and sensor measurements, previous visit."""
    vid = _visit_id(visit_id)
    _print(_signed_in(hospital, lambda c: c.visit(vid)))


@app.command()
def frame(
    visit_id: Annotated[str | None, typer.Argument(metavar="VISIT_ID")] = None,
    out: Annotated[
        Path | None, typer.Argument(metavar="OUT", help="a .y4m (the planes) or .png (RGB)")
    ] = None,
    camera: Annotated[str | None, typer.Option("--camera", metavar="N", help="camera 1..4")] = None,
    index: Annotated[
        str | None, typer.Option("--index", metavar="K", help="the manifest's frame index")
    ] = None,
    mask_out: Annotated[
        Path | None,
        typer.Option("--mask-out", metavar="MASK.png", help="the exact-ROI mask (255/0)"),
    ] = None,
    hospital: Hospital = None,
) -> None:
    """Export one decoded frame (OUT .y4m: the decoded planes exactly; .png: RGB)."""
    vid = _visit_id(visit_id)
    stream = _camera(camera)
    k = _index(index)
    target = _required(out, "OUT (a .y4m or .png file)")
    fmt = target.suffix.lower().lstrip(".")
    if fmt not in ("y4m", "png"):
        raise InputError(f"OUT must end in .y4m or .png, not {target.name!r}")
    if mask_out is not None and mask_out.suffix.lower() != ".png":
        raise InputError(f"--mask-out must end in .png, not {mask_out.name!r}")

    async def fetch(client: PhysicianClient) -> tuple[Any, bytes | None]:
        got = await client.frame(vid, stream, k, fmt)
        mask = await client.roi_mask(vid, stream, k) if mask_out is not None else None
        return got, mask

    got, mask = _signed_in(hospital, fetch)
    _write(target, got.data)
    if mask_out is not None and mask is not None:
        _write(mask_out, mask)
    _print(
        {
            "visit": vid,
            "stream": stream,
            "index": k,
            "out": str(target),
            "format": fmt,
            "bytes": len(got.data),
            "roi_exact": got.exact,
            "captured_at": got.captured_at,
            "mask_out": None if mask_out is None else str(mask_out),
        }
    )


@app.command()
def patients(
    hospital: Hospital = None,
    every: Annotated[
        bool, typer.Option("--all", help="every hospital signed in to, each marked")
    ] = False,
) -> None:
    """The patients you may see (your care team's), marked by hospital."""
    if every and hospital is not None:
        raise InputError("give --hospital NAME or --all, not both")
    if not every:
        name = _store().pick(hospital)
        found = _signed_in(name, lambda c: c.patients())
        _print({"patients": with_hospital(found, name), "errors": []})
        return
    settings = _settings()

    async def go() -> dict[str, Any]:
        async with Hospitals(_store(settings), timeout_s=settings.http_timeout_s) as hs:
            if not hs.names():
                hs.default()  # raises: not signed in
            got = await hs.gather(lambda c: c.patients())
        if not got.answers and got.failures:
            first = got.failures[0]
            raise Unreachable(f"no hospital answered: {first.hospital}: {first.error}")
        return {
            "patients": [p for n, ps in got.answers.items() for p in with_hospital(ps, n)],
            "errors": [f.to_json() for f in got.failures],
        }

    _print(asyncio.run(go()))


@app.command()
def visits(
    patient_id: Annotated[
        str | None, typer.Argument(metavar="[PATIENT_ID]", help="one patient's (default: all)")
    ] = None,
    hospital: Hospital = None,
) -> None:
    """Visits you may see, newest first: one patient's, or all."""
    pid = None if patient_id is None else _uuid(patient_id, "PATIENT_ID", "patient")
    name = _store().pick(hospital)
    found = _signed_in(name, lambda c: c.visits() if pid is None else c.patient_visits(pid))
    _print({"hospital": name, "patient": pid, "visits": with_hospital(found, name)})


@app.command()
def export(
    visit_id: Annotated[str | None, typer.Argument(metavar="VISIT_ID")] = None,
    out: Annotated[Path | None, typer.Argument(metavar="OUT", help="an .mp4 file")] = None,
    camera: Annotated[str | None, typer.Option("--camera", metavar="N", help="camera 1..4")] = None,
    hospital: Hospital = None,
) -> None:
    """Export a camera's video of the visit as H.264 MP4 (plays in any player; plaintext)."""
    vid = _visit_id(visit_id)
    stream = _camera(camera)
    target = _required(out, "OUT (an .mp4 file)")
    if target.suffix.lower() != ".mp4":
        raise InputError(f"OUT must end in .mp4, not {target.name!r}")
    part = target.with_name(target.name + ".part")

    async def fetch(client: PhysicianClient) -> int:
        size = 0
        try:
            with part.open("wb") as sink:
                async for chunk in client.export_mp4(vid, stream):
                    sink.write(chunk)
                    size += len(chunk)
        except OSError as exc:
            part.unlink(missing_ok=True)
            raise InputError(f"cannot write {target}: {exc.strerror or exc}") from exc
        except BaseException:
            part.unlink(missing_ok=True)  # a cut file is never left looking whole
            raise
        return size

    size = _signed_in(hospital, fetch)
    try:
        part.replace(target)
    except OSError as exc:
        part.unlink(missing_ok=True)
        raise InputError(f"cannot write {target}: {exc.strerror or exc}") from exc
    _print({"visit": vid, "stream": stream, "out": str(target), "format": "mp4", "bytes": size})


@app.command()
def compare(
    visit_id: Annotated[str | None, typer.Argument(metavar="VISIT_ID")] = None,
    previous_id: Annotated[
        str | None,
        typer.Argument(metavar="[PREVIOUS_ID]", help="default: the visit's previous one"),
    ] = None,
    hospital: Hospital = None,
) -> None:
    """Both visits' measurements (distance with its interval, wound) and the change."""
    vid = _visit_id(visit_id)
    prev = None if previous_id is None else _visit_id(previous_id, "PREVIOUS_ID")
    if prev == vid:
        raise InputError("PREVIOUS_ID is VISIT_ID itself")

    async def go(c: PhysicianClient) -> dict[str, Any]:
        current = await c.visit(vid)
        before_id = prev or current.get("previous_visit")
        before = await c.visit(str(before_id)) if before_id else None
        return compare_visits(current, before)

    _print(_signed_in(hospital, go))


@app.command()
def comments(
    visit_id: Annotated[str | None, typer.Argument(metavar="VISIT_ID")] = None,
    hospital: Hospital = None,
) -> None:
    """Every version of the visit's comments, oldest first (the last is the current)."""
    vid = _visit_id(visit_id)
    _print({"visit": vid, "comments": _signed_in(hospital, lambda c: c.comments(vid))})


@app.command()
def comment(
    visit_id: Annotated[str | None, typer.Argument(metavar="VISIT_ID")] = None,
    text: Annotated[
        str | None, typer.Argument(metavar="TEXT", help="the comment; - reads standard input")
    ] = None,
    hospital: Hospital = None,
) -> None:
    """Write the visit's comments (a new version; the earlier ones stay in the history)."""
    vid = _visit_id(visit_id)
    body = _comment_text(text)
    _print(_signed_in(hospital, lambda c: c.add_comment(vid, body)))


@app.command()
def view(
    hospital: Hospital = None,
    port: Annotated[
        int | None,
        typer.Option("--port", metavar="P", help="port on 127.0.0.1 (default: a free one)"),
    ] = None,
    no_browser: Annotated[
        bool, typer.Option("--no-browser", help="print the URL only, open no browser")
    ] = False,
) -> None:
    """Serve the viewer on 127.0.0.1, print `viewer: URL` and open it in the browser."""
    from physician_client.viewer.serve import serve

    settings = _settings()
    store = _store(settings)
    first = store.pick(hospital)  # not signed in at all: say so now
    chosen = settings.port if port is None else port
    if not 0 <= chosen <= 65535:
        raise InputError(f"--port must be 0..65535, not {chosen}")
    serve(store, first_hospital=first, port=chosen, open_browser=not no_browser,
          timeout_s=settings.http_timeout_s)  # fmt: skip


@app.command()
def download(
    visit_id: Annotated[str | None, typer.Argument(metavar="VISIT_ID")] = None,
    directory: Annotated[
        Path | None, typer.Argument(metavar="DIR", help="a new or empty folder")
    ] = None,
    use_passphrase: Annotated[
        bool,
        typer.Option(
            "--use-passphrase",
            help=f"protect with a passphrase ({PASSPHRASE_ENV} or a prompt) even where a "
            "keyring exists, to open it on another computer",
        ),
    ] = False,
    hospital: Hospital = None,
) -> None:
    """Copy a visit (media, measurements, comments) into DIR, encrypted (AES-256-GCM)."""
    from physician_client.download import download_visit

    vid = _visit_id(visit_id)
    target = _required(directory, "DIR (a new or empty folder)")
    keys = _key_source(_settings())

    def go(client: PhysicianClient) -> Awaitable[dict[str, Any]]:
        return download_visit(client, vid, target, keys, use_passphrase=use_passphrase)

    _print(_signed_in(hospital, go))


@app.command("open")
def open_download(
    directory: Annotated[
        Path | None, typer.Argument(metavar="DIR", help="a folder `download` wrote")
    ] = None,
    port: Annotated[
        int | None,
        typer.Option("--port", metavar="P", help="port on 127.0.0.1 (default: a free one)"),
    ] = None,
    no_browser: Annotated[
        bool, typer.Option("--no-browser", help="print the URL only, open no browser")
    ] = False,
    check: Annotated[
        bool, typer.Option("--check", help="verify only: print JSON, serve nothing")
    ] = False,
) -> None:
    """Verify a download and show it in the viewer offline (no hospital is asked)."""
    from physician_client.download import open_download as open_dir
    from physician_client.viewer.offline import OfflineHospitals
    from physician_client.viewer.serve import serve

    target = _required(directory, "DIR (a download's folder)")
    settings = _settings()
    chosen = settings.port if port is None else port
    if not 0 <= chosen <= 65535:
        raise InputError(f"--port must be 0..65535, not {chosen}")
    opened = open_dir(target, _key_source(settings))
    info = opened.info()
    if check:
        _print({**info, "verified": True})
        return
    units = sum(info["units"].values())
    print(f"telemed physician: verified {units} units in {info['files']} files; offline: "
          "nothing is sent to the hospital", file=sys.stderr, flush=True)  # fmt: skip
    serve(None, hospitals=OfflineHospitals(opened), first_hospital=opened.hospital, port=chosen,
          open_browser=not no_browser, offline=info)  # fmt: skip


@app.command()
def logout(hospital: Hospital = None) -> None:
    """End the sign-in at the hospital and forget it here."""
    store = _store()
    name = store.pick(hospital)
    revoked = False
    try:
        revoked = _signed_in(name, lambda c: c.logout())
    except (NotSignedIn, Unreachable):
        revoked = False  # forgotten here all the same; it ends at its idle timeout
    store.delete(name)
    _print({"hospital": name, "logged_out": True, "revoked": revoked})


def main(argv: list[str] | None = None) -> None:
    """``python -m physician_client``: the command group alone, errors in one line."""
    try:
        app(args=argv, prog_name="python -m physician_client", standalone_mode=True)
    except TelemedError as exc:
        print(f"telemed physician: error: {exc}", file=sys.stderr)
        sys.exit(exc.exit_code)
    except KeyboardInterrupt:
        sys.exit(130)
    except Exception as exc:  # a bug, not bad input: still one line unless debugging
        if os.environ.get("TELEMED_DEBUG"):
            raise
        print(
            f"telemed physician: internal error: {type(exc).__name__}: {exc} "
            "(set TELEMED_DEBUG=1 for the traceback)",
            file=sys.stderr,
        )
        sys.exit(70)
