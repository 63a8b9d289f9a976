"""``telemed server``: serve the file server, print a visit's manifest, scrub the storage,
back up and restore."""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import sys
import uuid
from pathlib import Path
from typing import Annotated, Any

import typer

from file_server.config import FileServerSettings
from shared.errors import ConfigurationError, InputError, TelemedError

app = typer.Typer(help="The hospital file server.", no_args_is_help=True)

DEFAULT_WORKDIR = Path("telemed-data")
Workdir = Annotated[Path, typer.Option(help="embedded data: database, keys, TLS, storage")]
#: Where ``telemed admin serve`` records its URL in the workdir.
ADMIN_URL_FILE = "admin-url"


class ScrubFailed(TelemedError):
    exit_code = 3
    title = "Storage damaged"
    slug = "scrub"


def _print(obj: Any) -> None:
    json.dump(obj, sys.stdout, sort_keys=False)
    sys.stdout.write("\n")
    sys.stdout.flush()


def _settings(workdir: Path, **overrides: Any) -> FileServerSettings:
    values = {k: v for k, v in overrides.items() if v is not None}
    settings = FileServerSettings(workdir=workdir, **values)
    if not (settings.keys_dir / "kek.key").exists():
        raise ConfigurationError(
            f"{workdir} holds no keys: run `telemed admin init --workdir {workdir}` first"
        )
    return settings


def recorded_admin_url(workdir: Path) -> str | None:
    """The URL ``telemed admin serve`` wrote into the workdir when it started."""
    try:
        return (workdir / ADMIN_URL_FILE).read_text().strip() or None
    except OSError:
        return None


def settle_heap() -> None:
    """Move what start-up allocated (modules, the app, the ORM's mappers: some 200,000
    objects) out of the garbage collector's reach (:func:`gc.freeze`).

    A full collection walks every tracked object; over the start-up heap it took 80-170 ms
    on this machine's cores, on the event loop, about as often as the media sessions'
    per-packet objects push enough survivors into the oldest generation (seconds apart):
    the UDP queues then fill and live frames arrive late. Frozen, a full collection walks
    only what was allocated since.
    """
    gc.collect()
    gc.freeze()


@app.command()
def serve(
    workdir: Workdir = DEFAULT_WORKDIR,
    host: Annotated[str | None, typer.Option(help="listen address")] = None,
    port: Annotated[int | None, typer.Option(help="HTTPS port (API + control channel)")] = None,
    admin_url: Annotated[str | None, typer.Option(help="the admin service (sign-in)")] = None,
    media_announce: Annotated[
        str | None, typer.Option(help="HOST:FIRST-LAST told to robots for the UDP sessions")
    ] = None,
    tls: Annotated[bool | None, typer.Option("--tls/--no-tls", help="serve HTTPS")] = None,
) -> None:
    """Serve the file server (HTTPS API and control channel on PORT, UDP media on its range)."""
    import uvicorn

    from file_server.app import create_app
    from file_server.ingest import parse_announce
    from shared.security.atrest import prepare_workdir
    from shared.security.tls import ensure_local_tls

    if media_announce is not None:
        try:
            parse_announce(media_announce)
        except ValueError as exc:
            raise InputError(str(exc)) from None
    settings = _settings(
        workdir, host=host, port=port, tls=tls, media_announce=media_announce,
        admin_url=admin_url or recorded_admin_url(workdir),
    )  # fmt: skip
    if host is not None:
        settings.media_host = host
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    prepare_workdir(settings.workdir, settings.resolved_database_url)  # umask 077, warns if wider
    certfile = keyfile = None
    if settings.tls:
        if settings.tls_cert_file and settings.tls_key_file:
            certfile, keyfile = str(settings.tls_cert_file), str(settings.tls_key_file)
        else:
            files = ensure_local_tls(settings.tls_dir, (settings.host,))
            certfile, keyfile = str(files.cert), str(files.key)
    config = uvicorn.Config(
        create_app(settings),
        host=settings.host,
        port=settings.port,
        log_level="info",
        access_log=False,
        ssl_certfile=certfile,
        ssl_keyfile=keyfile,
        ws_max_size=1 << 20,
        # no permessage-deflate: the live relay's messages are coded video, which does not
        # compress; deflating them cost 40 % of the server's loop at 32 viewers (py-spy)
        ws_per_message_deflate=False,
        timeout_graceful_shutdown=10,
    )
    server = uvicorn.Server(config)
    scheme = "https" if settings.tls else "http"

    async def run() -> None:
        task = asyncio.create_task(server.serve())
        while not server.started and not task.done():  # noqa: ASYNC110 (uvicorn has no event)
            await asyncio.sleep(0.05)
        if server.started:
            settle_heap()
            print(f"file server: {scheme}://{settings.host}:{settings.port}", flush=True)
        await task

    try:
        import uvloop  # the faster event loop where installed (uvicorn[standard] brings it)

        uvloop.run(run())
    except ImportError:
        asyncio.run(run())
    if not server.started:
        raise ConfigurationError(f"the file server could not listen on port {settings.port}")


async def _manifest(settings: FileServerSettings, visit_id: uuid.UUID) -> dict[str, Any]:
    from file_server.manifest import visit_manifest
    from shared.db.engine import make_engine, make_sessionmaker

    engine = make_engine(settings.resolved_database_url)
    try:
        async with make_sessionmaker(engine)() as db:
            return await visit_manifest(db, visit_id)
    finally:
        await engine.dispose()


@app.command()
def manifest(visit_id: str, workdir: Workdir = DEFAULT_WORKDIR) -> None:
    """What the server holds of a visit: per stream, each unit's index, time, key flag, SHA-256."""
    try:
        vid = uuid.UUID(visit_id)
    except ValueError:
        raise InputError(f"VISIT_ID must be a visit id (UUID), got {visit_id!r}") from None
    result = asyncio.run(_manifest(_settings(workdir), vid))
    _print(result)


@app.command()
def scrub(workdir: Workdir = DEFAULT_WORKDIR) -> None:
    """Re-read every stored object, check its authentication tag and SHA-256; quarantine what
    fails. Exit status 3 when anything is corrupt or missing."""
    from shared.security.keys import Keyring

    settings = _settings(workdir)
    keys = Keyring.load(settings.keys_dir)
    report = asyncio.run(_scrub(settings, keys.kek))
    _print(report)
    if report["corrupt"] or report["missing"]:
        raise ScrubFailed(
            f"{len(report['corrupt'])} corrupt and {len(report['missing'])} missing object(s)"
        )


async def _scrub(settings: FileServerSettings, kek: bytes) -> dict[str, Any]:
    from sqlalchemy import select

    from file_server.storage import open_store
    from file_server.storage.scrub import ObjectRecord
    from file_server.storage.scrub import scrub as run_scrub
    from shared.db import MediaSegment
    from shared.db.engine import make_engine, make_sessionmaker

    engine = make_engine(settings.resolved_database_url)
    store = open_store(settings.resolved_storage)
    try:
        async with make_sessionmaker(engine)() as db:
            rows = (await db.scalars(select(MediaSegment).order_by(MediaSegment.created_at))).all()
        records = [
            ObjectRecord(r.storage_key, str(r.id), str(r.encounter_id), r.sha256, r.size_bytes)
            for r in rows
        ]
        return (await run_scrub(store, kek, records)).as_json()
    finally:
        await store.aclose()
        await engine.dispose()


@app.command()
def backup(
    out: Annotated[Path, typer.Argument(help="the backup folder to create (must not exist)")],
    workdir: Workdir = DEFAULT_WORKDIR,
) -> None:
    """Back up the database, the stored media, the keys and the audit head log together,
    consistently, while visits go on; sealed under ``TELEMED_BACKUP_PASSPHRASE``."""
    from file_server.backup import passphrase_from_env, take_backup

    passphrase = passphrase_from_env()
    _print(asyncio.run(take_backup(_settings(workdir), out, passphrase)))


@app.command()
def restore(
    backup: Annotated[Path, typer.Argument(help="a folder written by `telemed server backup`")],
    workdir: Workdir = DEFAULT_WORKDIR,
) -> None:
    """Restore a backup into an empty workdir (and an empty database with
    ``TELEMED_DATABASE_URL``), checking every file first and scrubbing the result.
    Exit status 3 when the backup is damaged or a restored object fails the scrub."""
    from file_server.backup import passphrase_from_env, restore_backup

    passphrase = passphrase_from_env()
    report = asyncio.run(restore_backup(backup, FileServerSettings(workdir=workdir), passphrase))
    _print(report)
    scrubbed = report["scrub"]
    if scrubbed["corrupt"] or scrubbed["missing"]:
        raise ScrubFailed(
            f"restored, but {len(scrubbed['corrupt'])} corrupt and "
            f"{len(scrubbed['missing'])} missing object(s)"
        )
