"""``telemed robot``: run the daemon, print what it captured of a visit."""

from __future__ import annotations

import asyncio
import gc
import json
import logging
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import typer

from robot_client.config import RobotSettings
from shared.errors import ConfigurationError, InputError, NotFoundError, TelemedError

app = typer.Typer(help="The robot daemon.", no_args_is_help=True)
Workdir = Annotated[Path, typer.Option(help="the robot's data: spool, logs")]
DEFAULT_WORKDIR = Path("telemed-robot")
SPOOL_DIR = "spool"


class VisitIncomplete(TelemedError):
    exit_code = 4
    title = "Visit not fully acknowledged"
    slug = "incomplete"


def _print(obj: Any) -> None:
    json.dump(obj, sys.stdout)
    sys.stdout.write("\n")
    sys.stdout.flush()


@app.command()
def run(
    credentials: Annotated[Path, typer.Option(help="the robot's credentials file (0600)")],
    workdir: Workdir = DEFAULT_WORKDIR,
    cameras: Annotated[str, typer.Option(help="sim, a FOLDER of camera files, v4l2:DEV,...")] = (
        "sim"
    ),
    once: Annotated[bool, typer.Option("--once", help="run the next booked visit, then exit")] = (
        False
    ),
    visit_seconds: Annotated[float | None, typer.Option(help="simulated capture length")] = None,
    admin_url: Annotated[str | None, typer.Option(help="override the admin service URL")] = None,
    server_url: Annotated[str | None, typer.Option(help="override the file server URL")] = None,
    audio: Annotated[
        str | None,
        typer.Option(
            help="sim (synthetic voice), off, or a microphone FORMAT:DEVICE "
            "(alsa:hw:1); default: sim with simulated cameras, else off"
        ),
    ] = None,
    health: Annotated[
        str | None,
        typer.Option(help="serve GET /health on HOST:PORT (state, visit, spool, link; no PHI)"),
    ] = None,
    denoise: Annotated[
        str | None,
        typer.Option(
            help="off or temporal: the temporal denoise stage after de-interlacing "
            "(TELEMED_ROBOT_DENOISE; the exact ROI is then exact w.r.t. the denoised picture)"
        ),
    ] = None,
    unscheduled: Annotated[
        bool,
        typer.Option(
            "--unscheduled",
            help="with --once: open an unscheduled encounter now (no booking) for the "
            "physician on call, then run it as a booked visit",
        ),
    ] = False,
    patient_mrn: Annotated[
        str | None,
        typer.Option(
            help="with --unscheduled: the patient's MRN if identified on the spot "
            "(absent: registered unknown, merged later)"
        ),
    ] = None,
) -> None:
    """Follow the robot's agenda: capture, measure, stream and upload each booked visit."""
    from robot_client.credentials import load_credentials
    from robot_client.health import parse_listen
    from shared.security.atrest import prepare_workdir

    if health is not None:
        parse_listen(health)  # a bad address is one line before anything starts
    if unscheduled and not once:
        raise InputError("--unscheduled opens one encounter: use it with --once")
    if patient_mrn is not None and not unscheduled:
        raise InputError("--patient-mrn names the patient of an --unscheduled encounter")
    logging.basicConfig(
        level=logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s %(message)s",
        stream=sys.stderr,
    )
    values: dict[str, Any] = {
        "admin_url": admin_url,
        "server_url": server_url,
        "visit_seconds": visit_seconds,
        "audio": audio,
        "health": health,
        "denoise": denoise,
    }
    settings = RobotSettings(workdir=workdir, **{k: v for k, v in values.items() if v is not None})
    apply_threads(settings)
    creds = load_credentials(credentials)
    prepare_workdir(workdir, "")  # umask 077: the spool and logs are the robot's alone
    walk_in = Unscheduled(patient_mrn) if unscheduled else None
    result = asyncio.run(_serve(settings, creds, cameras, once, walk_in))
    if once:
        _print(result)
        if not result.get("complete"):
            raise VisitIncomplete("the server has not acknowledged everything of the visit")


def settle_heap() -> None:
    """Move what start-up allocated (the modules: numpy, OpenCV, httpx, the codecs; over
    100,000 objects) out of the garbage collector's reach (:func:`gc.freeze`).

    A full collection walks every tracked object: over that heap 70-90 ms on this
    machine's cores, on the event loop that sends the cameras' frames, seconds apart while
    a visit streams (the sessions allocate per packet). Frozen, it walks only what was
    allocated since.
    """
    gc.collect()
    gc.freeze()


def apply_threads(settings: RobotSettings) -> None:
    """The daemon process's OpenCV pool (``TELEMED_ROBOT_OPENCV_THREADS``; 0: OpenCV's
    default)."""
    import cv2

    cv2.setNumThreads(settings.opencv_threads or -1)


@dataclass(frozen=True)
class Unscheduled:
    """Open an unscheduled encounter first (``--unscheduled``), for this patient's MRN
    (``None``: registered unknown)."""

    patient_mrn: str | None = None


async def _serve(
    settings: RobotSettings,
    creds: Any,
    cameras: str,
    once: bool,
    unscheduled: Unscheduled | None = None,
) -> dict[str, Any]:
    import httpx

    from robot_client.agenda import AdminLink, parse_time
    from robot_client.audio import open_audio
    from robot_client.bedside import BedsideError
    from robot_client.daemon import VisitRun, next_booking
    from robot_client.health import DaemonStatus, HealthServer, parse_listen
    from robot_client.sources import open_source
    from robot_client.spool import Spool

    settle_heap()
    main = asyncio.current_task()
    loop = asyncio.get_running_loop()
    stopping: list[bool] = []

    def on_sigterm() -> None:
        stopping.append(True)
        if main is not None:
            main.cancel()

    loop.add_signal_handler(signal.SIGTERM, on_sigterm)
    admin = AdminLink(creds, settings.admin_url or creds.admin_url)
    spool = Spool(settings.workdir / SPOOL_DIR, creds.device_key, settings.spool_max_bytes)
    status = DaemonStatus(spool)
    health = HealthServer(status, *parse_listen(settings.health)) if settings.health else None
    log = logging.getLogger(__name__)
    result: dict[str, Any] = {}
    skip: set[str] = set()  # bookings whose visit failed for good
    try:
        if health is not None:
            await health.start()
        opened = None
        if unscheduled is not None:  # the encounter is booked now, then run as any booking
            opened = await admin.open_unscheduled(unscheduled.patient_mrn)
            log.info("unscheduled encounter booked: %s", opened["id"])
        while True:
            try:
                booking = opened or await next_booking(
                    admin, settings.agenda_wait_s if once else 3600.0, skip
                )
                opened = None
            except (httpx.HTTPError, OSError) as exc:
                if once:
                    raise
                status.error("admin-unreachable")
                log.warning("agenda not read (%s); retrying", type(exc).__name__)
                await asyncio.sleep(10.0)
                continue
            if booking is None:
                if once:
                    raise NotFoundError("no booked visit for this robot is due")
                continue
            status.set("travelling")
            wait = parse_time(booking["starts_at"]) - time.time()
            if wait > 0:
                log.info("next visit starts in %.0f s", wait)
                await asyncio.sleep(wait)
            source = open_source(cameras, visit_seconds=settings.visit_seconds,
                                 healing_day=settings.sim_healing_day,
                                 deinterlace=settings.deinterlace)  # fmt: skip
            if settings.sim_wristband and hasattr(source, "wristband"):
                source.wristband = settings.sim_wristband  # the nurse shows camera 1 the code
            simulated = cameras == "sim" or cameras.startswith("synthetic:")
            audio = open_audio(settings.audio or ("sim" if simulated else "off"))
            try:
                run = VisitRun(settings, creds, admin, spool, source, booking,
                               settings.server_url or creds.server_url, audio)  # fmt: skip
                status.run = run
                result = await run.run()
                if "patient_unknown" in booking:  # opened by --unscheduled
                    result["unscheduled"] = {
                        "appointment": str(booking["id"]),
                        "patient_unknown": bool(booking["patient_unknown"]),
                    }
                truth = _sim_truth(source)
                if truth is not None:
                    result["sim_truth"] = truth
            except BedsideError as exc:
                if once:
                    raise
                log.error("visit not started: %s", exc)
                skip.add(str(booking["id"]))
                status.error(exc.slug)
                status.set("fault")
                continue
            finally:
                status.run = None
                await source.aclose()
                if audio is not None:
                    audio.stop()
            if run.last_error is not None:
                status.last_error = run.last_error
            if run.failure:
                skip.add(str(booking["id"]))
            status.set("idle" if result.get("complete") and not run.failure else "fault")
            if once:
                if run.failure:
                    raise ConfigurationError(f"the server refused the visit: {run.failure}")
                return result
    except asyncio.CancelledError:
        if not stopping:
            raise
        return result
    finally:
        if health is not None:
            await health.aclose()
        await admin.aclose()
        spool.close()


def _sim_truth(source: Any) -> dict[str, float] | None:
    """The simulator's truth after a visit (None for other sources): the wound's true skin
    area and the laser-to-skin distance along the beam at mid-breath with the rig where it
    ended (breathing moves the skin by ``breathing_mm`` either side of it)."""
    patient = getattr(source, "patient", None)
    if patient is None or not callable(getattr(source, "truth_distance", None)):
        return None
    return {"wound_area_mm2": float(patient.wound.area_mm2),
            "distance_mm": float(source.truth_distance(0.0)),
            "breathing_mm": float(patient.breathing_mm)}  # fmt: skip


@app.command()
def manifest(visit_id: str, workdir: Workdir = DEFAULT_WORKDIR) -> None:
    """What the robot captured and encoded of a visit (the server manifest's format)."""
    from robot_client.spool import Spool

    path = workdir / SPOOL_DIR
    if not path.exists():
        raise InputError(f"{workdir} holds no spool (has `telemed robot run` used it?)")
    spool = Spool.open_metadata(path)
    try:
        result = spool.manifest(visit_id)
    finally:
        spool.close()
    if not result["streams"]:
        raise NotFoundError(f"the robot captured nothing of visit {visit_id}")
    _print(result)
