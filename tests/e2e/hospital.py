"""A hospital on loopback for end-to-end tests: real `telemed` processes, nothing in-process.

:class:`Hospital` initialises a workdir through the CLI, enrols staff, a patient and robots
(credentials files), serves the admin service and the file server as child processes, books
visits and runs robots (``telemed robot run --once``), exactly as ARCHITECTURE's service
contract says a hospital's scripts do.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import signal
import ssl
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import select

from admin import launcher
from shared.db import AuditEvent
from shared.db.engine import make_engine, make_sessionmaker

CHEAP_ARGON = {
    "TELEMED_ADMIN_ARGON2_TIME_COST": "1",
    "TELEMED_ADMIN_ARGON2_MEMORY_KIB": "64",
    "TELEMED_ADMIN_ARGON2_PARALLELISM": "1",
}
ADMIN_PW = "e2e-admin-passphrase-1"
DOCTOR_PW = "e2e-physician-passphrase-1"
NURSE_PW = "e2e-nurse-passphrase-1"
FMT = "%Y-%m-%dT%H:%M:%S+0000"


def free_port() -> int:
    """A TCP port for a service to listen on: below the ephemeral range, so only another
    pick can take it before the service binds it (the starts below retry then)."""
    return launcher.free_port()


def free_udp_range(count: int) -> int:
    """An even port P with P .. P+count-1 free for UDP."""
    from shared.net.udp import free_udp_ports

    return free_udp_ports(count)


class Hospital:
    """One hospital workdir and its services.

    Parameters
    ----------
    root : Path
        Folder for the workdir, robots' workdirs, logs.
    database_url : str or None
        ``TELEMED_DATABASE_URL`` for every service (None: the embedded SQLite file).
    """

    def __init__(self, root: Path, database_url: str | None = None) -> None:
        self.root = root
        self.workdir = root / "hospital"
        self.env = {**os.environ, **CHEAP_ARGON, "TELEMED_ADMIN_PASSWORD": ADMIN_PW}
        if database_url:
            self.env["TELEMED_DATABASE_URL"] = database_url
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.admin_port = free_port()
        self.server_port = free_port()
        self.media_first = free_udp_range(40)
        self.env["TELEMED_SERVER_MEDIA_FIRST_PORT"] = str(self.media_first)
        self.env["TELEMED_SERVER_MEDIA_LAST_PORT"] = str(self.media_first + 39)
        self.ids: dict[str, Any] = {}

    # --- the CLI -------------------------------------------------------------------------

    def cli(self, *args: str, env: dict[str, str] | None = None, ok: bool = True,
            timeout: float = 180) -> subprocess.CompletedProcess[str]:  # fmt: skip
        proc = subprocess.run(  # noqa: S603 (our own interpreter)
            [sys.executable, "-m", "shared.cli_entry", *args],
            capture_output=True,
            text=True,
            timeout=timeout,
            env={**self.env, **(env or {})},
            check=False,
        )
        if ok and proc.returncode != 0:
            raise AssertionError(f"telemed {' '.join(args[:3])}: exit {proc.returncode}: "
                                 f"{proc.stderr.strip()[-800:]}")  # fmt: skip
        return proc

    def js(self, *args: str, env: dict[str, str] | None = None) -> Any:
        return json.loads(self.cli(*args, env=env).stdout)

    def setup(self, robots: int = 1) -> None:
        """Workdir, a physician, a nurse, a patient in the physician's care, ``robots`` robots."""
        w = ("--workdir", str(self.workdir))
        self.cli("admin", "init", *w)
        self.ids["doctor"] = self.js("admin", "user", "add", "dr.e2e", "--role", "physician",
                                     "--name", "Dr E2E", *w,
                                     env={"TELEMED_NEW_PASSWORD": DOCTOR_PW})["id"]  # fmt: skip
        self.ids["nurse"] = self.js("admin", "user", "add", "nurse.e2e", "--role", "nurse",
                                    "--name", "Nurse E2E", *w,
                                    env={"TELEMED_NEW_PASSWORD": NURSE_PW})["id"]  # fmt: skip
        self.ids["patient"] = self.js("admin", "patient", "add", "MRN-E2E-1", "--family", "Doe",
                                      "--given", "Jane", *w)["id"]  # fmt: skip
        self.cli("admin", "patient", "assign", self.ids["patient"], self.ids["doctor"], *w)
        self.ids["robots"] = []
        for i in range(robots):
            cred = self.root / f"robot-{i}.json"
            robot = self.js("admin", "robot", "add", f"E2E-ROBOT-{i}", "--name", f"Robot {i}",
                            "--credentials-out", str(cred), *w)  # fmt: skip
            self.ids["robots"].append({"id": robot["id"], "credentials": cred})

    # --- services ------------------------------------------------------------------------

    @property
    def admin_url(self) -> str:
        return f"https://127.0.0.1:{self.admin_port}"

    @property
    def server_url(self) -> str:
        return f"https://127.0.0.1:{self.server_port}"

    @property
    def ca(self) -> Path:
        return self.workdir / "tls" / "ca.pem"

    def tls(self) -> ssl.SSLContext:
        """A client context trusting the hospital's CA."""
        return ssl.create_default_context(cafile=str(self.ca))

    def _spawn(
        self, name: str, args: list[str], env: dict[str, str] | None = None
    ) -> subprocess.Popen[bytes]:
        log = open(self.root / f"{name}.log", "ab")  # noqa: SIM115 (kept open for the child)
        proc = subprocess.Popen(  # noqa: S603
            [sys.executable, "-m", "shared.cli_entry", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            env={**self.env, **(env or {})},
            start_new_session=True,
        )
        self.procs[name] = proc
        return proc

    def wait_healthy(self, url: str, name: str, limit: float = 90) -> None:
        end = time.monotonic() + limit
        while time.monotonic() < end:
            proc = self.procs[name]
            if proc.poll() is not None:
                raise AssertionError(f"{name} exited {proc.returncode}: {self.log(name)[-1500:]}")
            try:
                if httpx.get(url + "/health", verify=self.tls(), timeout=2).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.3)
        raise AssertionError(f"{name} not healthy after {limit} s: {self.log(name)[-1500:]}")

    def _serve(
        self, name: str, args: Callable[[int], list[str]], port: int,
        env: dict[str, str] | None = None,
    ) -> int:  # fmt: skip
        """Spawn a service on ``port`` (``args(port)``) and wait until it is healthy; when
        it could not listen because the port was taken meanwhile, again on another port (up
        to ``launcher.BIND_ATTEMPTS`` starts). Returns the port it serves on."""
        for attempt in range(launcher.BIND_ATTEMPTS):
            path = self.root / f"{name}.log"
            start = path.stat().st_size if path.exists() else 0
            self._spawn(name, args(port), env)
            try:
                self.wait_healthy(f"https://127.0.0.1:{port}", name)
                return port
            except AssertionError:
                new = path.read_bytes()[start:].decode(errors="replace")
                taken = self.procs[name].poll() is not None and launcher.address_in_use(new)
                if not taken or attempt == launcher.BIND_ATTEMPTS - 1:
                    raise
                port = free_port()
        raise AssertionError("unreachable")

    def start_admin(self) -> None:
        self.admin_port = self._serve(
            "admin",
            lambda port: ["admin", "serve", "--workdir", str(self.workdir), "--port", str(port)],
            self.admin_port,
        )

    def start_server(
        self, *extra: str, name: str = "server", port: int | None = None,
        env: dict[str, str] | None = None,
    ) -> str:  # fmt: skip
        """Start a file server process (another than the first: its own ``name``, ``port``
        and ``env``, e.g. its media port range); returns its URL."""
        first = port is None

        def args(p: int) -> list[str]:
            w = ("--workdir", str(self.workdir))
            return ["server", "serve", *w, "--port", str(p), "--admin-url", self.admin_url, *extra]

        port = self._serve(name, args, port or self.server_port, env)
        if first:
            self.server_port = port
        return f"https://127.0.0.1:{port}"

    def kill(self, name: str) -> None:
        proc = self.procs.pop(name)
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()

    def log(self, name: str) -> str:
        path = self.root / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def stop(self) -> None:
        for proc in self.procs.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.procs.values():
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
        self.procs.clear()

    # --- visits --------------------------------------------------------------------------

    def book(self, robot: int = 0, start_in_s: float = 0.0, minutes: float = 20) -> str:
        now = dt.datetime.now(dt.UTC)
        start = now + dt.timedelta(seconds=start_in_s)
        appt = self.js("admin", "schedule", "add", "--robot", self.ids["robots"][robot]["id"],
                       "--patient", self.ids["patient"], "--physician", self.ids["doctor"],
                       "--nurse", self.ids["nurse"], "--start", start.strftime(FMT),
                       "--end", (now + dt.timedelta(minutes=minutes)).strftime(FMT),
                       "--workdir", str(self.workdir))  # fmt: skip
        return str(appt["id"])

    def robot_args(self, robot: int, cameras: str = "sim", seconds: float = 6,
                   server_url: str | None = None) -> list[str]:  # fmt: skip
        return ["robot", "run", "--workdir", str(self.root / f"robot-{robot}"),
                "--credentials", str(self.ids["robots"][robot]["credentials"]),
                "--cameras", cameras, "--once", "--visit-seconds", str(seconds),
                "--admin-url", self.admin_url,
                "--server-url", server_url or self.server_url]  # fmt: skip

    def start_robot(
        self,
        robot: int = 0,
        *,
        extra: tuple[str, ...] = (),
        env: dict[str, str] | None = None,
        **kw: Any,
    ) -> subprocess.Popen[bytes]:
        """``telemed robot run --once`` (``extra`` arguments after it, ``env`` on top of
        the hospital's)."""
        return self._spawn(f"robot-{robot}", [*self.robot_args(robot, **kw), *extra], env)

    def robot_result(
        self, robot: int = 0, timeout: float = 600, exit_code: int = 0
    ) -> dict[str, Any]:
        """The robot's JSON line once it exited with ``exit_code`` (another: the test
        fails; when a failure is expected, ``{}``)."""
        proc = self.procs[f"robot-{robot}"]
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired as exc:
            raise AssertionError(
                f"robot did not finish: {self.log(f'robot-{robot}')[-1500:]}"
            ) from exc
        text = self.log(f"robot-{robot}")
        assert proc.returncode == exit_code, f"robot exit {proc.returncode}: {text[-2000:]}"
        if exit_code:
            return {}
        lines = [ln for ln in text.splitlines() if ln.startswith("{")]
        return dict(json.loads(lines[-1]))

    def manifests(self, visit: str, robot: int = 0) -> tuple[dict[str, Any], dict[str, Any]]:
        server = self.js("server", "manifest", visit, "--workdir", str(self.workdir))
        robot_m = self.js(
            "robot", "manifest", visit, "--workdir", str(self.root / f"robot-{robot}")
        )
        return server, robot_m


def frames(manifest: dict[str, Any]) -> dict[str, list[tuple[int, str]]]:
    """Stream -> sorted (index, sha256) of a manifest."""
    return {
        s["stream"]: sorted((int(f["index"]), f["sha256"]) for f in s["frames"])
        for s in manifest["streams"]
    }


async def media_audit(db_url: str, visit: str) -> list[AuditEvent]:
    """The audit entries of a visit's media (its live views, its duplex calls)."""
    engine = make_engine(db_url)
    try:
        async with make_sessionmaker(engine)() as db:
            rows = await db.scalars(
                select(AuditEvent).where(
                    AuditEvent.entity_type == "Media", AuditEvent.entity_id == visit
                )
            )
            return list(rows.all())
    finally:
        await engine.dispose()
