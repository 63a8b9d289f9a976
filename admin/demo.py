"""``telemed demo``: the whole hospital on one machine, a simulated patient's two visits, the
comparison report and the physician's viewer.

What it does, one line of progress per step (with its time):

1. a fresh working directory (``./telemed-demo``, recreated at every run; a folder it did
   not make is refused), the embedded database (SQLite; ``TELEMED_DATABASE_URL`` points all
   of it at PostgreSQL instead, which must then be empty), keys, a local CA and server
   certificate; staff (a physician, a nurse), a patient in the physician's care and a robot
   enrolled through the admin API (so everything is audited), the robot's credentials file;
2. the admin service, the file server and ``telemed netem`` (Wi-Fi profile, relaying every
   media port the file server announces) as separate processes on free loopback ports;
3. two visits of the patient by the simulated robot (``telemed robot run --once --cameras
   sim``, its media through the emulated Wi-Fi link), :data:`DAYS_APART` days apart in the
   records and in the wound: the simulator's wound heals in between
   (``TELEMED_ROBOT_SIM_HEALING_DAY``: :func:`shared.sim.scene.healing`, smaller and less
   red), with its truth kept; the robot's acceptance tap on (``TELEMED_ROBOT_TAP_DIR`` =
   ``robot/tap``: its first exact-ROI input pictures per camera and visit, demo data like
   the rest, for a check against the physician's exported frames);
4. the comparison report, as the physician's client reads it (:mod:`admin.demo_report`);
5. the physician's viewer (``telemed physician view``), signed in: the line ``viewer: URL``;
6. unless ``--no-serve``: a third visit kept live (the viewer's live view and ROI redraw),
   serving until Ctrl-C, then every process stopped.

**The first visit's date.** A booking whose time has passed cannot be opened (the file
server's rule), and every time in the records is the server's clock, so the first visit
runs now like the second. Once it is stored (every unit acknowledged), the demo moves that
visit's clinical times - its booking, its start, its frames' capture times, its
measurements - :data:`DAYS_APART` days back, in one transaction with an audit entry saying
so (``detail.demo_backdated_days``). The audit trail and the rows' own write times keep the
real moments. Nothing in the services knows about it; it is the demo's staging, applied
only to a workdir this command made. The simulated wound is at healing day 0 in the first
visit and day :data:`DAYS_APART` in the second, so the records and the wound agree.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import IO, Annotated, Any

import typer

from shared.errors import ConfigurationError, TelemedError

app = typer.Typer(help="The whole system on one machine: two visits, the report, the viewer.")

DEMO_MARKER = "DEMO-DATA"
SAMPLE_PASSWORD_ENV = "TELEMED_DEMO_PASSWORD"  # noqa: S105 (a variable name)
#: Days between the two visits (in the records and in the simulated wound's healing).
DAYS_APART = 5.0
#: Seconds of capture per stored visit (15 sets/s of four cameras, and the voice).
VISIT_SECONDS = 6.0
#: The longest the live visit runs while the demo serves.
LIVE_SECONDS = 3600.0
#: UDP ports of the file server's media range (five RTP/RTCP pairs per visit).
MEDIA_PORTS = 40
#: How long one stored visit may take, robot start to exit.
VISIT_LIMIT_S = 240.0
PHYSICIAN, NURSE, MRN, ROBOT = "dr.demo", "nurse.demo", "MRN-DEMO-1", "DEMO-ROBOT-1"


class DemoFailed(TelemedError):
    exit_code = 1
    title = "Demo failed"
    slug = "demo-failed"


class Progress:
    """One line per step on standard output, with the time since the start and its own."""

    def __init__(self, out: IO[str] | None = None) -> None:
        self.t0 = time.monotonic()
        self.out = out or sys.stdout
        self.steps: list[tuple[str, float]] = []

    def line(self, text: str) -> None:
        print(text, file=self.out, flush=True)

    def step(self, what: str, started: float, detail: str = "") -> None:
        took = time.monotonic() - started
        self.steps.append((what, took))
        now = time.monotonic() - self.t0
        self.line(f"[{now:6.1f} s] {what}{': ' + detail if detail else ''} ({took:.1f} s)")


class Processes:
    """The demo's child processes (``telemed ...`` in their own sessions, so Ctrl-C reaches
    the demo only, which stops them in order), each logging to ``logs/NAME.log``."""

    def __init__(self, logs: Path, env: dict[str, str]) -> None:
        self.logs = logs
        self.env = env
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._files: list[IO[bytes]] = []

    def spawn(
        self, name: str, args: list[str], env: dict[str, str] | None = None, stdout: bool = False
    ) -> subprocess.Popen[bytes]:
        log = open(self.logs / f"{name}.log", "ab")  # noqa: SIM115 (kept open for the child)
        out = open(self.logs / f"{name}.out", "wb") if stdout else log  # noqa: SIM115
        self._files.extend({log, out})
        proc = subprocess.Popen(  # noqa: S603 (our own interpreter and arguments)
            [sys.executable, "-m", "shared.cli_entry", *args],
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=log,
            env={**self.env, **(env or {})},
            start_new_session=True,
        )
        self.procs[name] = proc
        return proc

    def log(self, name: str) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def out(self, name: str) -> str:
        path = self.logs / f"{name}.out"
        return path.read_text(errors="replace") if path.exists() else ""

    def check(self, name: str) -> None:
        proc = self.procs[name]
        if proc.poll() is not None:
            tail = self.log(name).strip().splitlines()[-1:] or ["(no output)"]
            raise DemoFailed(f"{name} exited with status {proc.returncode}: {tail[0][-300:]} "
                             f"(log: {self.logs / (name + '.log')})")  # fmt: skip

    def stop(self, name: str, timeout: float = 20.0) -> int | None:
        """SIGTERM, then SIGKILL after ``timeout``; the exit status (None: it was gone)."""
        proc = self.procs.pop(name, None)
        if proc is None:
            return None
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        return proc.returncode

    def stop_all(self) -> dict[str, int | None]:
        order = sorted(self.procs, key=lambda n: (not n.startswith("robot"), n != "viewer",
                                                   n != "netem", n != "server", n))  # fmt: skip
        stopped = {name: self.stop(name) for name in order}
        for f in self._files:
            f.close()
        self._files.clear()
        return stopped


def _wait_for(what: str, ready: Callable[[], bool], check: Callable[[], None], limit: float,
              poll: float = 0.2) -> None:  # fmt: skip
    end = time.monotonic() + limit
    while not ready():
        check()
        if time.monotonic() > end:
            raise DemoFailed(f"{what} did not come within {limit:.0f} s")
        time.sleep(poll)


def _healthy(url: str, ca: Path) -> Callable[[], bool]:
    import ssl

    import httpx

    verify = ssl.create_default_context(cafile=str(ca))

    def ready() -> bool:
        try:
            return httpx.get(url + "/health", verify=verify, timeout=2).status_code == 200
        except httpx.HTTPError:
            return False

    return ready


_LOG_TIME = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3}) ")


def _phases(log: str, started: float) -> str:
    """Where a robot visit's time went, from its log: start-up, bedside and positioning,
    capture, the wound report and the last uploads."""
    marks: dict[str, float] = {}
    for line in log.splitlines():
        m = _LOG_TIME.match(line)
        if not m:
            continue
        t = datetime.strptime(m.group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()
        for key, needle in (("open", "visit opened"), ("positioning", "state: positioning"),
                            ("capture", "state: in visit"), ("wound", "wound report on"),
                            ("end", "")):  # fmt: skip
            if needle and needle in line and key not in marks:
                marks[key] = t
        marks["end"] = t
    if "capture" not in marks:
        return ""
    parts = [f"start-up {marks.get('positioning', marks['capture']) - started:.1f} s"]
    if "positioning" in marks:
        parts.append(f"positioning {marks['capture'] - marks['positioning']:.1f} s")
    parts.append(f"capture {VISIT_SECONDS:.0f} s")
    tail = marks["end"] - marks["capture"] - VISIT_SECONDS
    parts.append(f"report + last uploads {max(tail, 0.0):.1f} s")
    return ", ".join(parts)


class Demo:
    """One run of the demo on ``workdir`` (see the module docstring)."""

    def __init__(self, workdir: Path, progress: Progress) -> None:
        from admin.launcher import free_port
        from shared.net.udp import free_udp_ports

        self.workdir = workdir.resolve()
        self.p = progress
        self.logs = self.workdir / "logs"
        self.admin_password = os.environ.get("TELEMED_ADMIN_PASSWORD") or secrets.token_urlsafe(18)
        self.staff_password = os.environ.get(SAMPLE_PASSWORD_ENV) or secrets.token_urlsafe(18)
        self.admin_port, self.server_port = free_port(), free_port()
        self.media_first = free_udp_ports(MEDIA_PORTS)
        self.announce_first = free_udp_ports(MEDIA_PORTS)
        while abs(self.announce_first - self.media_first) < MEDIA_PORTS:
            self.announce_first = free_udp_ports(MEDIA_PORTS)
        env = {k: v for k, v in os.environ.items() if not k.startswith("TELEMED_ROBOT_")}
        env.update({
            "TELEMED_SERVER_MEDIA_FIRST_PORT": str(self.media_first),
            "TELEMED_SERVER_MEDIA_LAST_PORT": str(self.media_first + MEDIA_PORTS - 1),
            "TELEMED_PHYSICIAN_HOME": str(self.workdir / "physician"),
            "TELEMED_PHYSICIAN_USE_KEYRING": "0",  # the demo's sign-in stays in the workdir
        })  # fmt: skip
        self.procs = Processes(self.logs, env)
        self.ids: dict[str, str] = {}
        self.robot_credentials = self.workdir / "robot-credentials.json"
        self.visits: list[dict[str, Any]] = []  # the robot's result of each stored visit
        self.days: list[float] = []

    @property
    def admin_url(self) -> str:
        return f"https://127.0.0.1:{self.admin_port}"

    @property
    def server_url(self) -> str:
        return f"https://127.0.0.1:{self.server_port}"

    @property
    def tap_dir(self) -> Path:
        """The robot's acceptance tap (:mod:`robot_client.tap`: its first exact-ROI input
        pictures per camera and visit, for the end-to-end test's bit-exact check)."""
        return self.workdir / "robot" / "tap"

    @property
    def ca(self) -> Path:
        return self.workdir / "tls" / "ca.pem"

    @property
    def database_url(self) -> str:
        from admin.config import AdminSettings

        return AdminSettings(workdir=self.workdir).resolved_database_url

    # --- 1. the records ------------------------------------------------------------------

    def prepare(self) -> None:
        started = time.monotonic()
        self.logs.mkdir(parents=True, exist_ok=True)
        asyncio.run(self._enrol())
        backend = "PostgreSQL" if self.database_url.startswith("postgresql") else "SQLite"
        self.p.step("workdir, keys, certificates, staff, patient, robot enrolled", started,
                    f"{self.workdir} ({backend})")  # fmt: skip

    async def _enrol(self) -> None:
        from admin.cli import _reserve_credentials_file, _write_credentials
        from admin.client import connect
        from admin.config import AdminSettings
        from admin.setup import initialise

        settings = AdminSettings(workdir=self.workdir)
        await initialise(settings, "admin", self.admin_password)
        ca_pem = self.ca.read_text(encoding="ascii")
        async with connect(self.workdir) as c:
            await c.login("admin", self.admin_password)
            for username, name, role in ((PHYSICIAN, "Dr Dana Demo", "physician"),
                                         (NURSE, "Nina Demo", "nurse")):  # fmt: skip
                user = await c.call("POST", "/users", json={
                    "username": username, "display_name": name, "role": role,
                    "password": self.staff_password})  # fmt: skip
                self.ids[username] = str(user["id"])
            patient = await c.call("POST", "/patients", json={
                "identifier": MRN, "family_name": "Doe", "given_name": "Jane"})  # fmt: skip
            self.ids["patient"] = str(patient["id"])
            await c.call("POST", f"/patients/{patient['id']}/care-team",
                         json={"practitioner_id": self.ids[PHYSICIAN]})  # fmt: skip
            fd = _reserve_credentials_file(self.robot_credentials)
            try:
                robot = await c.call("POST", "/robots", json={
                    "serial_number": ROBOT, "display_name": "Demo ward robot",
                    "location": "Demo ward"})  # fmt: skip
            except BaseException:
                os.close(fd)
                self.robot_credentials.unlink(missing_ok=True)
                raise
            self.ids["robot"] = str(robot["robot"]["id"])
            _write_credentials(fd, self.robot_credentials, {
                "robot_id": self.ids["robot"], "serial_number": ROBOT,
                "client_secret": str(robot["client_secret"]),
                "device_key_hex": str(robot["device_key_hex"]), "ca_pem": ca_pem,
                "admin_url": self.admin_url, "server_url": self.server_url})  # fmt: skip

    # --- 2. the services -----------------------------------------------------------------

    def start_services(self) -> None:
        started = time.monotonic()
        w = ["--workdir", str(self.workdir)]
        last = self.media_first + MEDIA_PORTS - 1
        a_first, a_last = self.announce_first, self.announce_first + MEDIA_PORTS - 1
        self.procs.spawn("admin", ["admin", "serve", *w, "--port", str(self.admin_port)])
        announce = f"127.0.0.1:{a_first}-{a_last}"
        self.procs.spawn("server", ["server", "serve", *w, "--port", str(self.server_port),
                                    "--admin-url", self.admin_url,
                                    "--media-announce", announce])  # fmt: skip
        self.procs.spawn("netem", ["netem", "--listen", f"127.0.0.1:{a_first}-{a_last}",
                                   "--to", f"127.0.0.1:{self.media_first}-{last}",
                                   "--profile", "wifi", "--duration", "86400"])  # fmt: skip
        for name, url in (("admin", self.admin_url), ("server", self.server_url)):
            _wait_for(f"the {name} service", _healthy(url, self.ca),
                      lambda n=name: self.procs.check(n), 120)  # type: ignore[misc]  # fmt: skip
        self.procs.check("netem")
        self.p.step(
            "admin service, file server, Wi-Fi link (telemed netem) up",
            started,
            f"{self.admin_url}, {self.server_url}, media via 127.0.0.1:{a_first}-{a_last}",
        )

    # --- 3. the visits -------------------------------------------------------------------

    async def _book(self, minutes: float) -> str:
        from admin.client import connect

        now = datetime.now(UTC)
        async with connect(self.workdir, url=self.admin_url, ca_file=self.ca) as c:
            await c.login("admin", self.admin_password)
            appt = await c.call("POST", "/appointments", json={
                "robot_id": self.ids["robot"], "patient_id": self.ids["patient"],
                "practitioner_id": self.ids[PHYSICIAN], "nurse_id": self.ids[NURSE],
                "starts_at": now.isoformat(),
                "ends_at": (now + timedelta(minutes=minutes)).isoformat()})  # fmt: skip
        return str(appt["id"])

    async def _end_booking(self, appointment_id: str) -> None:
        """The visit took less than its booking: the booking ends now, freeing the robot."""
        from admin.client import connect

        async with connect(self.workdir, url=self.admin_url, ca_file=self.ca) as c:
            await c.login("admin", self.admin_password)
            await c.call("PATCH", f"/appointments/{appointment_id}",
                         json={"ends_at": datetime.now(UTC).isoformat()})  # fmt: skip

    def _robot(self, name: str, day: float, seconds: float) -> None:
        self.procs.spawn(name, [
            "robot", "run", "--workdir", str(self.workdir / "robot"),
            "--credentials", str(self.robot_credentials), "--cameras", "sim", "--once",
            "--visit-seconds", str(seconds), "--admin-url", self.admin_url,
            "--server-url", self.server_url,
        ], env={"TELEMED_ROBOT_SIM_HEALING_DAY": str(day),
                "TELEMED_ROBOT_TAP_DIR": str(self.tap_dir)}, stdout=True)  # fmt: skip

    def visit(self, number: int, day: float, backdate_days: float) -> None:
        started, wall = time.monotonic(), time.time()
        appointment = asyncio.run(self._book(minutes=30))
        name = f"robot-visit-{number}"
        self._robot(name, day, VISIT_SECONDS)
        proc = self.procs.procs[name]
        try:
            proc.wait(VISIT_LIMIT_S)
        except subprocess.TimeoutExpired:
            raise DemoFailed(f"visit {number} did not finish within {VISIT_LIMIT_S:.0f} s "
                             f"(log: {self.logs / (name + '.log')})") from None  # fmt: skip
        if proc.returncode != 0:
            self.procs.check(name)
        lines = [ln for ln in self.procs.out(name).splitlines() if ln.startswith("{")]
        if not lines:
            raise DemoFailed(f"visit {number}: the robot printed no result")
        result = json.loads(lines[-1])
        self.procs.procs.pop(name)
        if not result.get("complete"):
            raise DemoFailed(f"visit {number} was not fully acknowledged: {result}")
        asyncio.run(self._end_booking(appointment))
        self.visits.append(result)
        self.days.append(day)
        when = "today"
        if backdate_days:
            asyncio.run(self._backdate(result["visit"], backdate_days))
            when = f"recorded {backdate_days:g} days ago"
        truth = result.get("sim_truth") or {}
        self.p.step(
            f"visit {number} stored ({when}; wound at healing day {day:g})", started,
            f"{result['frames_captured']} frames of 4 cameras + {result.get('audio_units', 0)} "
            f"audio units acknowledged, true area {truth.get('wound_area_mm2', 0):.0f} mm2; "
            + _phases(self.procs.log(name), wall),
        )  # fmt: skip

    async def _backdate(self, visit_id: str, days: float) -> None:
        """Move one stored visit's clinical times ``days`` back (see the module docstring)."""
        import uuid

        from sqlalchemy import select

        from shared.db import Appointment, Encounter
        from shared.db.audit import AuditAction, AuditOutcome, append_audit
        from shared.db.engine import make_engine, make_sessionmaker
        from shared.db.media import (
            DistanceMeasurement,
            MediaFrame,
            MediaSegment,
            SensorReading,
            WoundMeasurement,
        )
        from shared.security.keys import Keyring

        delta = timedelta(days=days)
        vid = uuid.UUID(visit_id)
        keys = Keyring.load(self.workdir / "keys")
        engine = make_engine(self.database_url)
        try:
            async with make_sessionmaker(engine)() as db:
                visit = await db.get(Encounter, vid)
                if visit is None:
                    raise DemoFailed(f"visit {visit_id} is not in the records")
                rows: list[tuple[Any, tuple[str, ...]]] = [
                    (visit, ("period_start", "bedside_confirmed_at"))
                ]
                if visit.appointment_id is not None:
                    appt = await db.get(Appointment, visit.appointment_id)
                    rows.append((appt, ("starts_at", "ends_at")))
                tables: list[tuple[Any, tuple[str, ...]]] = [
                    (MediaSegment, ("starts_at", "ends_at")),
                    (MediaFrame, ("captured_at",)),
                    (DistanceMeasurement, ("measured_at",)),
                    (WoundMeasurement, ("measured_at",)),
                    (SensorReading, ("measured_at",)),
                ]
                for model, cols in tables:
                    found = await db.scalars(select(model).where(model.encounter_id == vid))
                    rows.extend((row, cols) for row in found)
                for row, cols in rows:
                    for col in cols:
                        value = getattr(row, col, None)
                        if value is not None:
                            setattr(row, col, value - delta)
                await db.flush()
                await append_audit(
                    db, keys.audit_key, actor_kind="system", actor_role="demo",
                    action=AuditAction.update, entity_type="Encounter", entity_id=visit_id,
                    patient_id=visit.patient_id, outcome=AuditOutcome.success,
                    detail={"demo_backdated_days": days, "why": "telemed demo stages an "
                            "earlier visit: its clinical times moved back; written now"},
                )  # fmt: skip
                await db.commit()
        finally:
            await engine.dispose()

    # --- 4. the report -------------------------------------------------------------------

    async def _physician_reads(self) -> tuple[list[Any], list[Any]]:
        from physician_client.client import PhysicianClient, sign_in
        from physician_client.session import SessionStore

        store = SessionStore(self.workdir / "physician", use_keyring=False)
        session = await sign_in(
            self.server_url,
            PHYSICIAN,
            self.staff_password,
            ca_pem=self.ca.read_text(encoding="ascii"),
            hospital="demo",
        )
        store.save(session)
        async with PhysicianClient(session, on_refresh=store.save) as c:
            views = [await c.visit(str(v["visit"])) for v in self.visits]
            manifests = [await c.manifest(str(v["visit"])) for v in self.visits]
        return views, manifests

    def report(self) -> dict[str, Any]:
        from admin import demo_report

        started = time.monotonic()
        views, manifests = asyncio.run(self._physician_reads())
        report = demo_report.build(views, manifests, self.visits, self.days, None)
        self.p.step(f"{PHYSICIAN} signed in; both visits read from the file server", started)
        self.p.line("")
        self.p.line(f"Comparison of the two visits (what `telemed physician compare "
                    f"{report['visits'][-1]['id']}` summarises):")  # fmt: skip
        self.p.line(demo_report.text(report))
        self.p.line("")
        return report

    # --- 5. the viewer -------------------------------------------------------------------

    def viewer(self) -> str:
        started = time.monotonic()
        self.procs.spawn("viewer", ["physician", "view", "--no-browser"], stdout=True)
        found: list[str] = []

        def ready() -> bool:
            found[:] = [ln for ln in self.procs.out("viewer").splitlines()
                        if ln.startswith("viewer: ")]  # fmt: skip
            return bool(found)

        _wait_for("the viewer", ready, lambda: self.procs.check("viewer"), 90)
        url = found[0].split("viewer: ", 1)[1].strip() + f"#patient={self.ids['patient']}"
        self.p.step("physician's viewer up", started, f"signed in as {PHYSICIAN}")
        return url

    # --- 6. the live visit ---------------------------------------------------------------

    def live(self, day: float) -> None:
        started = time.monotonic()
        asyncio.run(self._book(minutes=LIVE_SECONDS / 60 + 5))
        self._robot("robot-live", day, LIVE_SECONDS)
        _wait_for("the live visit", lambda: "default ROI" in self.procs.log("robot-live"),
                  lambda: self.procs.check("robot-live"), 180)  # fmt: skip
        self.p.step(
            "live visit in progress",
            started,
            f"up to {LIVE_SECONDS / 60:.0f} min: the viewer's live view and ROI redraw",
        )

    def stop(self) -> dict[str, int | None]:
        return self.procs.stop_all()


def _fresh_workdir(workdir: Path) -> None:
    if (workdir / DEMO_MARKER).exists():
        shutil.rmtree(workdir)  # the demo's own sample data: start afresh every time
    elif workdir.exists() and (not workdir.is_dir() or any(workdir.iterdir())):
        raise ConfigurationError(f"{workdir} exists and is not a demo folder; choose another")
    workdir.mkdir(parents=True, exist_ok=True)
    (workdir / DEMO_MARKER).write_text("data of `telemed demo`; deleted on its next run\n")


def _stopped(name: str, rc: int | None) -> str:
    """How a child ended: ``ok`` when it stopped on SIGTERM as it should (the live robot
    exits 4, its visit not fully acknowledged, when stopped mid-visit)."""
    if rc in (0, -signal.SIGTERM, 128 + signal.SIGTERM, None):
        return f"{name} ok"
    if name == "robot-live" and rc == 4:
        return f"{name} ok (stopped mid-visit)"
    return f"{name} exit {rc}"


class _Stop(Exception):
    """SIGTERM to the demo: stop like Ctrl-C."""


@app.callback(invoke_without_command=True)
def demo(
    workdir: Annotated[Path, typer.Option(help="the demo's folder (recreated)")] = Path(
        "telemed-demo"
    ),
    serve: Annotated[
        bool, typer.Option("--serve/--no-serve", help="keep a live visit and serve until Ctrl-C")
    ] = True,
    json_out: Annotated[
        Path | None, typer.Option("--json-out", help="also write the report as JSON here")
    ] = None,
) -> None:
    """Run the hospital on this machine: two visits of a simulated patient, the comparison
    report, the physician's viewer; then (unless --no-serve) a live visit until Ctrl-C."""
    progress = Progress()
    _fresh_workdir(workdir)
    run = Demo(workdir, progress)

    def on_term(_sig: int, _frame: Any) -> None:
        raise _Stop

    previous = signal.signal(signal.SIGTERM, on_term)
    # Ctrl-C stops the demo even when it was started with SIGINT ignored (a background job
    # of a script, where the shell sets SIG_IGN and Python keeps it): kill -INT works too.
    previous_int = signal.signal(signal.SIGINT, signal.default_int_handler)
    serving = interrupted = False
    try:
        run.prepare()
        run.start_services()
        run.visit(1, day=0.0, backdate_days=DAYS_APART)
        run.visit(2, day=DAYS_APART, backdate_days=0.0)
        report = run.report()
        report["viewer_url"] = url = run.viewer()
        if json_out is not None:
            json_out.write_text(json.dumps(report, indent=2) + "\n")
        progress.line(f"viewer: {url}")
        progress.line(
            f"  (the patient's latest visit beside the previous one, signed in as "
            f"{PHYSICIAN}; the link works once, in a browser on this machine)"
        )
        if "TELEMED_ADMIN_PASSWORD" not in os.environ:
            progress.line(f"  admin password: {run.admin_password}")
        if SAMPLE_PASSWORD_ENV not in os.environ:
            progress.line(f"  {PHYSICIAN} / {NURSE} password: {run.staff_password}")
        progress.line(f"  admin API {run.admin_url}/docs, file server {run.server_url} "
                      f"(trust {run.ca}); logs in {run.logs}")  # fmt: skip
        if serve:
            run.live(day=DAYS_APART)
            serving = True
            progress.line("Serving; Ctrl-C stops every process.")
            while True:
                for name in ("admin", "server", "netem", "viewer"):
                    run.procs.check(name)
                time.sleep(1.0)
    except (KeyboardInterrupt, _Stop):
        progress.line("")
        progress.line("stopping ...")
        interrupted = not serving  # while serving, Ctrl-C is how the demo ends
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGINT, previous_int)
        started = time.monotonic()
        stopped = run.stop()
        if stopped:
            progress.step(
                "every process stopped",
                started,
                ", ".join(_stopped(n, rc) for n, rc in stopped.items()),
            )
    if interrupted:
        raise typer.Exit(130)
