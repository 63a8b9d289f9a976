"""Benchmark ``server``: the file server's ingest, its storage and its index, on this machine.

Ingest
    A hospital on loopback as ``tests/e2e/hospital.py`` builds it, real processes only:
    ``telemed admin init`` of a fresh workdir, staff, a patient and the robots enrolled
    through the CLI (``--credentials-out``), ``telemed admin serve`` and ``telemed server
    serve`` as child processes (TLS with the workdir's CA, the embedded SQLite database by
    default), bookings through the admin API. The robots are *N* :class:`VisitRun` objects
    (the daemon's real visit logic: spool, four live SRTP sessions, acknowledgements, spool
    uploads) on one event loop in ONE load-generator process
    (``python -m benchmarks.server loadgen``), each reading a ``synthetic:4e6:30`` source
    (:mod:`robot_client.synthetic`: 4 cameras of 4 Mbit/s at 30 fps, no vision or codec work
    beyond the daemon's default ROI on the first set) and the simulator's voice
    (:class:`robot_client.audio.SyntheticVoiceSource`: Opus at 32 kbit/s in 20 ms packets,
    its own RTP session, RFC 7587), counted apart under ``audio``. Each source starts its
    frame clock when its visit's streams are open, so every unit can go out live; what the
    daemon captures before that is uploaded by design and would say nothing about the
    server. The spools live on tmpfs: N robots' spool syncs on this machine's one disk,
    beside the server's, would measure the load generator (one run with
    ``disk_spool_robots`` robots puts them on disk).

    Per N: frames captured (the robots' spools) and sent live (the senders' counts); live =
    units the server stored from a live session within its deadline (``media_frame.live``,
    the receiver's *on time*: complete within 200 ms of the frame's first packet), and
    /metrics' ``frames_received_live``/``late``/``uploaded`` deltas; stored = the server's
    manifest (``file_server.manifest.visit_manifest``, what ``telemed server manifest``
    prints) equal, index and SHA-256, to the robot's spool manifest; uploaded = new units the
    server took from the spools (never counted live). Because *on time* starts at a frame's
    first packet as the server reads it, a server that falls behind would still call its
    frames on time: the kernel's receive queues of the server's RTP sockets
    (``/proc/net/udp``, sampled every 100 ms, converted to the equivalent time of one 4 Mbit/s
    stream), the robots' lateness in handing sets out and their capture-to-acknowledgement
    times show whether it does. CPU: user + system seconds per second of wall time
    (``/proc/PID/stat`` of the server, getrusage of the load generator) over the same window,
    from the first set to the last acknowledgement, beside the whole machine's (``/proc/stat``,
    PSI): the cores are shared with other work, so ``quiet_wait_s`` may hold each run until
    they are free.

Storage
    Sealed objects (:func:`file_server.storage.throughput.measure_write_read`: seal +
    durable ``put``, ``get`` + open) on a :class:`LocalVolume` and on an :class:`S3Store`
    against moto's ``ThreadedMotoServer`` on loopback (in this process), beside ``dd
    conv=fsync`` and plain Python ``write`` + ``fsync`` of the same sizes and counts. Reads
    come from the page cache for all of them (the objects were just written; dropping the
    cache needs root and would not be the server's case either).

Records
    ``media_frame`` rows per second through the recorder's insert path
    (:meth:`file_server.recorder.Recorder._index`: the segments' rows by the ORM, the frames'
    rows in one executemany, one commit per batch) on PostgreSQL (a database created and
    dropped here) and on SQLite (WAL, ``synchronous = FULL``), in batches like the flusher's:
    1, 4 and 16 segments of 16 frames (a 30 fps stream seals every 0.5 s).

Frame at a time
    :mod:`benchmarks.frame_at`: a decoded frame at a time (``GET .../frames?at=T``, the
    planes and the PNG) of a stored 720p stream, libx264 layer at GOP 60 and the seed's at
    GOP 50, served by the file server app in-process on one core, random times and
    playback; p50/p99 beside the must (p99 <= 150 ms) and the machine's load average.
    ``python -m benchmarks.frame_at`` runs this section alone.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import os
import platform
import re
import resource
import secrets
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from importlib import metadata
from pathlib import Path
from typing import Any, Protocol

import httpx

SPEC = "synthetic:4e6:30"
BITRATE, FPS, CAMERAS = 4e6, 30.0, 4
#: The must: this many robots at >= LIVE_MUST live and every unit stored.
MUST_ROBOTS, LIVE_MUST = 4, 0.999
#: UDP ports per visit the server reserves (five RTP/RTCP pairs).
PORTS_PER_VISIT = 10
CHEAP_ARGON = {
    "TELEMED_ADMIN_ARGON2_TIME_COST": "1",
    "TELEMED_ADMIN_ARGON2_MEMORY_KIB": "64",
    "TELEMED_ADMIN_ARGON2_PARALLELISM": "1",
}
ADMIN_PASSWORD = secrets.token_urlsafe(16)  # a throwaway hospital in a temp folder
STAFF_PASSWORD = secrets.token_urlsafe(16)
PACKAGES = (
    "telemed",
    "fastapi",
    "starlette",
    "uvicorn",
    "uvloop",
    "httptools",
    "websockets",
    "sqlalchemy",
    "aiosqlite",
    "asyncpg",
    "alembic",
    "cryptography",
    "httpx",
    "pydantic",
    "prometheus-client",
    "numpy",
    "opencv-python-headless",
    "moto",
    "aiobotocore",
    "botocore",
    "werkzeug",
    "py-spy",
)
MB = 1_000_000


# --- the machine ------------------------------------------------------------------------


def machine() -> dict[str, Any]:
    """What this ran on: CPU model and flags, cores, memory, OS, Python, package versions."""
    cpu: dict[str, str] = {}
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, value = line.partition(":")
            cpu.setdefault(key.strip(), value.strip())
    mem = None
    with contextlib.suppress(OSError, ValueError, IndexError):
        mem = int(Path("/proc/meminfo").read_text().split()[1]) * 1024
    versions = {}
    for name in PACKAGES:
        with contextlib.suppress(metadata.PackageNotFoundError):
            versions[name] = metadata.version(name)
    return {
        "cpu_model": cpu.get("model name"),
        "cpu_flags": cpu.get("flags", "").split(),
        "cpu_mhz": cpu.get("cpu MHz"),
        "cores_logical": os.cpu_count(),
        "cores_usable": len(os.sched_getaffinity(0)),
        "memory_bytes": mem,
        "load_average_at_start": [round(x, 2) for x in os.getloadavg()],
        "os": platform.platform(),
        "python": f"{platform.python_implementation()} {platform.python_version()}",
        "sqlite": sqlite3.sqlite_version,
        "packages": versions,
    }


def _filesystem(path: Path) -> dict[str, Any]:
    """The mount holding ``path`` (device, type) and its free bytes."""
    best = ("", "", "")
    with contextlib.suppress(OSError):
        for line in Path("/proc/mounts").read_text().splitlines():
            dev, mnt, kind = line.split()[:3]
            if str(path.resolve()).startswith(mnt) and len(mnt) >= len(best[1]):
                best = (dev, mnt, kind)
    return {
        "device": best[0],
        "mount": best[1],
        "type": best[2],
        "free_bytes": shutil.disk_usage(path).free,
    }


# --- CPU and kernel counters -----------------------------------------------------------


def _proc_cpu(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (all its threads)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _self_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _machine_busy() -> tuple[float, float]:
    """(CPU seconds all cores spent busy, seconds some task waited for a CPU: PSI) so far."""
    busy = stall = 0.0
    with contextlib.suppress(OSError, ValueError):
        f = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
        busy = (sum(f[:8]) - f[3] - f[4]) / os.sysconf("SC_CLK_TCK")  # less idle and iowait
    with contextlib.suppress(OSError, ValueError, IndexError):
        some = Path("/proc/pressure/cpu").read_text().split("\n", 1)[0]
        stall = int(some.rpartition("total=")[2]) / 1e6
    return busy, stall


def _udp_rcvbuf_errors() -> int:
    """The kernel's count of UDP datagrams dropped for full receive buffers (whole machine)."""
    with contextlib.suppress(OSError, ValueError):
        rows = [ln.split() for ln in Path("/proc/net/snmp").read_text().splitlines()]
        udp = [r for r in rows if r and r[0] == "Udp:"]
        return int(udp[1][udp[0].index("RcvbufErrors")])
    return 0


def _udp_sockets(first: int, last: int) -> dict[str, tuple[int, int, int]]:
    """Loopback UDP sockets bound to ``first..last``: inode -> (port, rx_queue bytes, drops)."""
    out = {}
    with contextlib.suppress(OSError):
        for line in Path("/proc/net/udp").read_text().splitlines()[1:]:
            f = line.split()
            addr, _, port_hex = f[1].partition(":")
            port = int(port_hex, 16)
            if addr == "0100007F" and first <= port <= last:
                out[f[9]] = (port, int(f[4].split(":")[1], 16), int(f[-1]))
    return out


def _truesize(payload: int = 1200, count: int = 64) -> float:
    """Bytes of receive-queue memory one ``payload``-byte loopback datagram takes (what
    ``/proc/net/udp``'s rx_queue counts), measured on an unread socket."""
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        rx.bind(("127.0.0.1", 0))
        port = rx.getsockname()[1]
        for _ in range(count):
            tx.sendto(b"\0" * payload, ("127.0.0.1", port))
        time.sleep(0.05)
        queued = [q for p, q, _ in _udp_sockets(port, port).values() if p == port]
        return queued[0] / count if queued and queued[0] else 2.0 * payload
    finally:
        rx.close()
        tx.close()


class _Backlog(threading.Thread):
    """Samples the receive queues of the server's media sockets every ``period`` seconds."""

    def __init__(self, first: int, last: int, period: float = 0.1) -> None:
        super().__init__(daemon=True, name="udp-backlog")
        self.first, self.last, self.period = first, last, period
        self.max_socket = 0  # bytes, one RTP socket
        self.max_total = 0  # bytes, all of them at one moment
        self.samples = 0
        self.busy_samples = 0  # samples where some RTP socket held more than 64 KiB
        # (RTP socket, sample) pairs, and those whose queue held more than 100 / 200 ms of
        # one 4 Mbit/s stream: the share of stream time a packet arriving then waited so long
        self.socket_samples = 0
        self.over_100ms = 0
        self.over_200ms = 0
        self.drops: dict[str, int] = {}
        self._start_drops: dict[str, int] = {}
        self._halt = threading.Event()

    def run(self) -> None:
        self._start_drops = {k: v[2] for k, v in _udp_sockets(self.first, self.last).items()}
        while not self._halt.wait(self.period):
            socks = _udp_sockets(self.first, self.last)
            rtp = [q for port, q, _ in socks.values() if port % 2 == 0]
            self.samples += 1
            if rtp:
                self.max_socket = max(self.max_socket, max(rtp))
                self.max_total = max(self.max_total, sum(rtp))
                self.busy_samples += any(q > 65536 for q in rtp)
                ms = [1000 * q * _PAYLOAD_SHARE / (BITRATE / 8) for q in rtp]
                self.socket_samples += len(ms)
                self.over_100ms += sum(x > 100 for x in ms)
                self.over_200ms += sum(x > 200 for x in ms)
            for inode, (_, _, drops) in socks.items():
                self.drops[inode] = drops - self._start_drops.get(inode, 0)

    def stop(self) -> None:
        self._halt.set()
        self.join(2)


# --- the hospital -----------------------------------------------------------------------


def _free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class Hospital:
    """A hospital workdir and its two services on loopback (``tests/e2e/hospital.py``'s way).

    Parameters
    ----------
    root : Path
        Folder for the workdir, the robots' credentials, spools and logs.
    database_url : str or None
        ``TELEMED_DATABASE_URL`` of every process (None: the embedded SQLite file).
    max_visits : int
        Visits the server may hold (its port range is sized for them: the server keeps a
        visit's port block until it restarts).
    """

    def __init__(self, root: Path, database_url: str | None, max_visits: int) -> None:
        from shared.net.udp import free_udp_ports

        self.root = root
        self.workdir = root / "hospital"
        self.admin_port, self.server_port = _free_tcp_port(), _free_tcp_port()
        self.media_first = free_udp_ports(PORTS_PER_VISIT * max_visits)
        self.media_last = self.media_first + PORTS_PER_VISIT * max_visits - 1
        self.env = {
            **os.environ,
            **CHEAP_ARGON,
            "TELEMED_ADMIN_PASSWORD": ADMIN_PASSWORD,
            "TELEMED_SERVER_MEDIA_FIRST_PORT": str(self.media_first),
            "TELEMED_SERVER_MEDIA_LAST_PORT": str(self.media_last),
            "TELEMED_SERVER_MAX_VISITS": str(max_visits),
        }
        self.env.pop("TELEMED_DATABASE_URL", None)
        if database_url:
            self.env["TELEMED_DATABASE_URL"] = database_url
        self.database_url = database_url or f"sqlite+aiosqlite:///{self.workdir / 'telemed.db'}"
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.ids: dict[str, str] = {}
        self.robots: list[dict[str, str]] = []
        self._token: str | None = None
        self._t0 = datetime.now(UTC).replace(microsecond=0)

    @property
    def admin_url(self) -> str:
        return f"https://127.0.0.1:{self.admin_port}"

    @property
    def server_url(self) -> str:
        return f"https://127.0.0.1:{self.server_port}"

    @property
    def ca(self) -> str:
        return str(self.workdir / "tls" / "ca.pem")

    def cli(self, *args: str, env: dict[str, str] | None = None) -> Any:
        """``telemed ARGS`` in a child process; its JSON output."""
        proc = subprocess.run(  # noqa: S603 (our own interpreter)
            [sys.executable, "-m", "shared.cli_entry", *args],
            capture_output=True,
            text=True,
            timeout=180,
            env={**self.env, **(env or {})},
            check=False,
        )
        if proc.returncode != 0:
            raise RuntimeError(
                f"telemed {' '.join(args[:3])}: exit {proc.returncode}: "
                f"{proc.stderr.strip()[-600:]}"
            )
        return json.loads(proc.stdout) if proc.stdout.strip() else None

    def setup(self, robots: int) -> None:
        """Workdir, a physician, a nurse, a patient in the physician's care, the robots."""
        w = ("--workdir", str(self.workdir))
        pw = {"TELEMED_NEW_PASSWORD": STAFF_PASSWORD}
        self.cli("admin", "init", *w)
        self.ids["doctor"] = self.cli(
            "admin",
            "user",
            "add",
            "dr.bench",
            "--role",
            "physician",
            "--name",
            "Dr Bench",
            *w,
            env=pw,
        )["id"]
        self.ids["nurse"] = self.cli(
            "admin",
            "user",
            "add",
            "nurse.bench",
            "--role",
            "nurse",
            "--name",
            "Nurse Bench",
            *w,
            env=pw,
        )["id"]
        self.ids["patient"] = self.cli(
            "admin", "patient", "add", "MRN-BENCH-1", "--family", "Bench", "--given", "Pat", *w
        )["id"]
        self.cli("admin", "patient", "assign", self.ids["patient"], self.ids["doctor"], *w)
        for i in range(robots):
            cred = self.root / f"robot-{i}.json"
            out = self.cli(
                "admin",
                "robot",
                "add",
                f"BENCH-ROBOT-{i}",
                "--name",
                f"Robot {i}",
                "--credentials-out",
                str(cred),
                "--admin-url",
                self.admin_url,
                "--server-url",
                self.server_url,
                *w,
            )
            self.robots.append({"id": str(out["id"]), "credentials": str(cred)})

    def _spawn(self, name: str, args: list[str]) -> None:
        log = open(self.root / f"{name}.log", "ab")  # noqa: SIM115 (kept open for the child)
        self.procs[name] = subprocess.Popen(  # noqa: S603
            [sys.executable, "-m", "shared.cli_entry", *args],
            stdout=log,
            stderr=subprocess.STDOUT,
            env=self.env,
            start_new_session=True,
        )

    def _wait_healthy(self, url: str, name: str, limit: float = 90) -> None:
        end = time.monotonic() + limit
        while time.monotonic() < end:
            if self.procs[name].poll() is not None:
                raise RuntimeError(f"{name} exited: {self.log(name)[-1500:]}")
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(url + "/health", verify=self.ca, timeout=2).status_code == 200:
                    return
            time.sleep(0.3)
        raise RuntimeError(f"{name} not healthy after {limit} s: {self.log(name)[-1500:]}")

    def start(self) -> None:
        w = ["--workdir", str(self.workdir)]
        self._spawn("admin", ["admin", "serve", *w, "--port", str(self.admin_port)])
        self._wait_healthy(self.admin_url, "admin")
        self._spawn(
            "server",
            ["server", "serve", *w, "--port", str(self.server_port), "--admin-url", self.admin_url],
        )
        self._wait_healthy(self.server_url, "server")

    @property
    def server_pid(self) -> int:
        return self.procs["server"].pid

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

    def sign_out(self) -> None:
        """Forget the admin's token: the next booking signs in again."""
        self._token = None

    def book(self, robot: int, slot: int) -> dict[str, Any]:
        """A booking of ``robot`` in slot ``slot`` (3 min apart, 2 min long, starting now:
        a visit may open 30 min before its booking starts)."""
        if self._token is None:
            resp = httpx.post(
                self.admin_url + "/auth/token",
                verify=self.ca,
                data={"grant_type": "password", "username": "admin", "password": ADMIN_PASSWORD},
            )
            resp.raise_for_status()
            self._token = str(resp.json()["access_token"])
        start = self._t0 + timedelta(minutes=3 * slot)
        body = {
            "robot_id": self.robots[robot]["id"],
            "patient_id": self.ids["patient"],
            "practitioner_id": self.ids["doctor"],
            "nurse_id": self.ids["nurse"],
            "starts_at": start.isoformat(),
            "ends_at": (start + timedelta(minutes=2)).isoformat(),
        }
        resp = httpx.post(
            self.admin_url + "/appointments",
            json=body,
            verify=self.ca,
            headers={"Authorization": f"Bearer {self._token}"},
        )
        if resp.status_code >= 400:
            raise RuntimeError(f"booking refused: {resp.status_code} {resp.text[:300]}")
        return dict(resp.json())

    def metrics(self) -> dict[str, float]:
        text = httpx.get(self.server_url + "/metrics", verify=self.ca, timeout=10).text
        out = {}
        for line in text.splitlines():
            if line and not line.startswith("#"):
                name, _, value = line.rpartition(" ")
                out[name] = float(value)
        return out


# --- the load generator (its own process) -----------------------------------------------


class _Probe:
    """Counts what one :class:`VisitRun` does, through its own methods (wrapped)."""

    def __init__(self, run: Any, visits_file: Path | None = None) -> None:
        from shared.protocol import control as msg

        self.run = run
        self.captured: dict[tuple[str, int], float] = {}
        self.ack_latency: list[float] = []
        self.uploaded = 0
        self.stream_opens = 0
        self.senders: list[dict[str, Any]] = []
        emit, on_message = run._emit, run._on_message
        upload, close, open_stream = run._upload, run._close_senders, run._open_stream

        def _emit(units: list[Any]) -> Any:  # sync or async, as the daemon's is
            for u in units:
                self.captured[(u.stream, u.index)] = u.captured_at
            return emit(units)

        async def _on_message(m: Any) -> None:
            if isinstance(m, msg.Stored):
                now = time.time()
                for i in msg.expand(m.ranges):
                    at = self.captured.pop((m.stream, i), None)
                    if at is not None:
                        self.ack_latency.append(now - at)
            await on_message(m)

        async def _upload(stream: str, units: list[Any]) -> int:
            self.uploaded += len(units)
            return int(await upload(stream, units))

        async def _close_senders(drain: float) -> None:
            self.senders.extend(s.stats() for s in run.senders.values())
            await close(drain)

        async def _open_stream(*args: Any) -> None:
            self.stream_opens += 1
            await open_stream(*args)
            if visits_file is not None and self.stream_opens == 1:  # the visit is live
                with visits_file.open("a") as f:
                    f.write(f"{run.visit_id}\n")

        run._emit = _emit
        run._on_message = _on_message
        run._upload = _upload
        run._close_senders = _close_senders
        run._open_stream = _open_stream

    def figures(self, result: dict[str, Any] | BaseException) -> dict[str, Any]:
        source = self.run.source
        late = sorted(source.late)
        acks = sorted(self.ack_latency)

        def total(key: str) -> int:
            return sum(int(s.get(key) or 0) for s in self.senders)

        return {
            "visit": self.run.visit_id,
            "result": result if isinstance(result, dict) else {"error": repr(result)},
            "failure": self.run.failure,
            "frames_captured": self.run.frames_captured,
            "frames_sent_live": total("frames_sent"),
            "packets_sent": total("packets_sent"),
            "fec_packets": total("fec_packets"),
            "rtx_packets": total("rtx_packets"),
            "nacks_received": total("nacks_received"),
            "key_frame_requests": total("key_frame_requests"),
            "units_uploaded": self.uploaded,
            "stream_opens": self.stream_opens,
            "acked_live": len(acks),
            "ack_ms": _quantiles(acks),
            "sets": len(late),
            "sets_late_over_50ms": sum(x > 0.05 for x in late),
            "set_lateness_ms": _quantiles(late),
            "late_sets_ms": [round(1000 * x) for x in source.late if x > 0.02],
        }


def _quantiles(values: list[float]) -> dict[str, float | None]:
    """p50 / p99 / max of sorted seconds, in ms."""
    if not values:
        return {"p50": None, "p99": None, "max": None}

    def q(p: float) -> float:
        return round(1000 * values[min(len(values) - 1, round(p * (len(values) - 1)))], 1)

    return {"p50": q(0.5), "p99": q(0.99), "max": round(1000 * values[-1], 1)}


async def _loadgen(cfg: dict[str, Any]) -> dict[str, Any]:
    import numpy as np

    from robot_client.agenda import AdminLink
    from robot_client.audio import SyntheticVoiceSource
    from robot_client.cli import settle_heap
    from robot_client.config import RobotSettings
    from robot_client.credentials import load_credentials
    from robot_client.daemon import VisitRun
    from robot_client.pipeline import default_roi
    from robot_client.sources import Picture, open_source
    from robot_client.spool import Spool
    from robot_client.synthetic import HEIGHT, WIDTH, SyntheticSource

    probes, admins, spools = [], [], []
    for r in cfg["robots"]:
        creds = load_credentials(Path(r["credentials"]))
        settings = RobotSettings(
            workdir=Path(r["workdir"]), visit_seconds=cfg["seconds"], retry_s=cfg["retry_s"]
        )
        admin = AdminLink(creds, cfg["admin_url"])
        await admin.token()  # signed in before the clock starts
        spool = Spool(Path(r["workdir"]) / "spool", creds.device_key, settings.spool_max_bytes)
        source = open_source(cfg["spec"], visit_seconds=cfg["seconds"])
        assert isinstance(source, SyntheticSource)
        run = VisitRun(settings, creds, admin, spool, source, r["appointment"], cfg["server_url"],
                       SyntheticVoiceSource())  # fmt: skip
        source.gate = run.connected
        probes.append(_Probe(run, Path(cfg["visits_file"]) if cfg.get("visits_file") else None))
        admins.append(admin)
        spools.append(spool)
    # the daemon's first set runs the wound network for the default ROI: load it now
    y = np.zeros((HEIGHT, WIDTH), np.uint8)
    c = np.full((HEIGHT // 2, WIDTH // 2), 128, np.uint8)
    default_roi(Picture((y, c, c), time.time(), 1, 0, False))
    settle_heap()  # as the daemon does at start-up (robot_client.cli)
    print("READY", flush=True)
    t0, c0 = time.monotonic(), _self_cpu()
    results = await asyncio.gather(*(p.run.run() for p in probes), return_exceptions=True)
    wall, cpu = time.monotonic() - t0, _self_cpu() - c0
    for admin, spool, p in zip(admins, spools, probes, strict=True):
        await p.run.source.aclose()
        await admin.aclose()
        spool.close()
    return {
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "robots": [p.figures(r) for p, r in zip(probes, results, strict=True)],
    }


def loadgen_main() -> None:
    """``python -m benchmarks.server loadgen`` (configuration in the environment: the
    credentials files' paths are no secret, but ``ps`` shows argv to every user)."""
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s %(message)s")
    cfg = json.loads(os.environ["TELEMED_BENCH_CONFIG"])
    print(json.dumps(asyncio.run(_loadgen(cfg))), flush=True)


# --- one ingest point -------------------------------------------------------------------


async def _stored(db_url: str, visits: list[tuple[str, Path]]) -> dict[str, int]:
    """The server's manifests against the robots' spool manifests, and the live rows."""
    from sqlalchemy import func, select

    from file_server.manifest import visit_manifest
    from robot_client.spool import Spool
    from shared.db import MediaFrame
    from shared.db.engine import make_engine, make_sessionmaker

    out = {
        "robot_units": 0,
        "stored_equal": 0,
        "stored_other": 0,
        "server_extra": 0,
        "stored_live": 0,
        "not_live_in_last_second": 0,  # of their stream: lost at the stream's end
        "not_live_elsewhere": 0,
        # the audio session's units (counted apart: the figures above are the cameras')
        "audio_units": 0,
        "audio_stored_equal": 0,
        "audio_live": 0,
    }
    engine = make_engine(db_url)
    try:
        sessions = make_sessionmaker(engine)
        for visit, spool_dir in visits:
            async with sessions() as db:
                server = await visit_manifest(db, uuid.UUID(visit))
                live_by_stream = dict(
                    (
                        await db.execute(
                            select(MediaFrame.stream, func.count())
                            .where(
                                MediaFrame.encounter_id == uuid.UUID(visit),
                                MediaFrame.live.is_(True),
                            )
                            .group_by(MediaFrame.stream)
                        )
                    )
                    .tuples()
                    .all()
                )
                not_live = (
                    await db.execute(
                        select(MediaFrame.stream, MediaFrame.frame_index).where(
                            MediaFrame.encounter_id == uuid.UUID(visit),
                            MediaFrame.live.is_(False),
                        )
                    )
                ).all()
            spool = Spool.open_metadata(spool_dir)
            try:
                robot = spool.manifest(visit)
            finally:
                spool.close()
            held = {
                (s["stream"], f["index"]): f["sha256"]
                for s in server["streams"]
                for f in s["frames"]
            }
            sent = {
                (s["stream"], f["index"]): f["sha256"]
                for s in robot["streams"]
                for f in s["frames"]
            }
            audio = {k: v for k, v in sent.items() if k[0] == "audio"}
            video = {k: v for k, v in sent.items() if k[0] != "audio"}
            out["robot_units"] += len(video)
            out["stored_equal"] += sum(held.get(k) == v for k, v in video.items())
            out["stored_other"] += sum(k in held and held[k] != v for k, v in sent.items())
            out["server_extra"] += len(held.keys() - sent.keys())
            out["stored_live"] += sum(n for st, n in live_by_stream.items() if st != "audio")
            out["audio_units"] += len(audio)
            out["audio_stored_equal"] += sum(held.get(k) == v for k, v in audio.items())
            out["audio_live"] += int(live_by_stream.get("audio", 0))
            video_not_live = [(st, i) for st, i in not_live if st != "audio"]
            last = {s["stream"]: max(f["index"] for f in s["frames"]) for s in robot["streams"]}
            tail = sum(i > last.get(st, 0) - FPS for st, i in video_not_live)
            out["not_live_in_last_second"] += tail
            out["not_live_elsewhere"] += len(video_not_live) - tail
    finally:
        await engine.dispose()
    return out


def wait_quiet(limit_s: float, cores: float = 0.3, window_s: float = 2.0) -> dict[str, float]:
    """Wait (at most ``limit_s``) until this machine's other processes use under ``cores``
    over ``window_s`` (the benchmark's own are idle between runs); what it waited and saw."""
    t0 = time.monotonic()
    while True:
        b0 = _machine_busy()[0]
        time.sleep(window_s)
        load = (_machine_busy()[0] - b0) / window_s
        if load < cores or time.monotonic() - t0 >= limit_s:
            return {"waited_s": round(time.monotonic() - t0, 1), "machine_cores": round(load, 2)}


class Watchers(Protocol):
    """Viewers of the live visits during an ingest point (:mod:`benchmarks.relay`)."""

    visits_file: Path

    def start(self, h: Hospital, robots: int, seconds: float) -> None: ...

    def finish(self) -> dict[str, Any]: ...


def ingest_point(
    h: Hospital,
    n: int,
    seconds: float,
    slot: int,
    spool_root: Path,
    profile: Path | None = None,
    watchers: Watchers | None = None,
) -> dict[str, Any]:
    """N robots' visits at once: the load generator's figures, the server's, the checks;
    with ``watchers``, viewers of every live visit beside them (under ``viewers``: the
    watchers' own figures, their CPU inside the window)."""
    h.sign_out()  # a fresh admin token for the bookings (tokens live 5 minutes)
    robots: list[dict[str, Any]] = []
    for i in range(n):
        workdir = spool_root / f"robot-{i}"
        robots.append(
            {
                "credentials": h.robots[i]["credentials"],
                "workdir": str(workdir),
                "appointment": h.book(i, slot),
            }
        )
    cfg = {
        "robots": robots,
        "spec": SPEC,
        "seconds": seconds,
        "retry_s": 60.0,
        "admin_url": h.admin_url,
        "server_url": h.server_url,
    }
    if watchers is not None:
        cfg["visits_file"] = str(watchers.visits_file)
    env = {**h.env, "TELEMED_BENCH_CONFIG": json.dumps(cfg)}
    env["PYTHONPATH"] = str(Path(__file__).resolve().parent.parent)
    before = h.metrics()
    gen = subprocess.Popen(  # noqa: S603 (our own interpreter and module)
        [sys.executable, "-m", "benchmarks.server", "loadgen"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,  # a scheduling group of its own, as the server has
    )
    assert gen.stdout is not None
    line = gen.stdout.readline().strip()
    if line != "READY":
        _, err = gen.communicate(timeout=30)
        raise RuntimeError(f"load generator failed: {line} {err.strip()[-1500:]}")
    if watchers is not None:
        watchers.start(h, n, seconds)
    t0, s0, drops0 = time.monotonic(), _proc_cpu(h.server_pid), _udp_rcvbuf_errors()
    (busy0, stall0), me0, admin0 = _machine_busy(), _self_cpu(), _proc_cpu(h.procs["admin"].pid)
    backlog = _Backlog(h.media_first, h.media_last)
    backlog.start()
    spy = None
    if profile is not None:
        spy = subprocess.Popen(  # noqa: S603
            [
                _pyspy() or "py-spy",
                "record",
                "--pid",
                str(h.server_pid),
                "--rate",
                str(PROFILE_RATE),
                "--duration",
                str(int(seconds)),
                "--format",
                "raw",
                "--threads",
                "--nonblocking",
                "--output",
                str(profile),
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
    out, err = gen.communicate(timeout=seconds + 180)
    wall, server_cpu = time.monotonic() - t0, _proc_cpu(h.server_pid) - s0
    busy, stall = (a - b for a, b in zip(_machine_busy(), (busy0, stall0), strict=True))
    load = {"busy": busy, "stall": stall, "orchestrator": _self_cpu() - me0,
            "admin": _proc_cpu(h.procs["admin"].pid) - admin0}  # fmt: skip
    backlog.stop()
    if spy is not None:
        spy.wait(60)
    if gen.returncode != 0:
        raise RuntimeError(f"load generator exit {gen.returncode}: {err.strip()[-1500:]}")
    gen_out = json.loads(out.strip().splitlines()[-1])
    after = h.metrics()
    visits = [
        (r["visit"], Path(robots[i]["workdir"]) / "spool")
        for i, r in enumerate(gen_out["robots"])
        if r["visit"]
    ]
    check = asyncio.run(_stored(h.database_url, visits))
    fig = _summarise(
        n,
        seconds,
        wall,
        server_cpu,
        gen_out,
        before,
        after,
        check,
        backlog,
        _udp_rcvbuf_errors() - drops0,
        load,
    )
    if watchers is not None:
        fig["viewers"] = watchers.finish()
    return fig


def _summarise(
    n: int,
    seconds: float,
    wall: float,
    server_cpu: float,
    gen: dict[str, Any],
    before: dict[str, float],
    after: dict[str, float],
    check: dict[str, int],
    backlog: _Backlog,
    rcvbuf_errors: int,
    load: dict[str, float],
) -> dict[str, Any]:
    robots = gen["robots"]

    def metric(name: str) -> int:
        return int(after.get(name, 0) - before.get(name, 0))

    def total(key: str) -> int:
        return sum(int(r[key]) for r in robots)

    captured = total("frames_captured")
    streams = n * CAMERAS
    stream_bytes_s = BITRATE / 8
    acks = sorted(x for r in robots for x in [r["ack_ms"]["p99"]] if x is not None)
    queue_ms = 1000 * backlog.max_socket * _PAYLOAD_SHARE / stream_bytes_s
    # sets the robots (the load generator's loop) handed out more than 200 ms after capture
    slow_sets = sum(x > 200 for r in robots for x in r["late_sets_ms"])
    sockets = max(1, backlog.socket_samples)
    fig = {
        "robots": n,
        "streams": streams,
        "seconds": seconds,
        "frames_captured": captured,
        "frames_sent_live": total("frames_sent_live"),
        "frames_live": check["stored_live"],
        "audio": {
            "units": check["audio_units"],
            "live": round(check["audio_live"] / check["audio_units"], 6)
            if check["audio_units"]
            else None,
            "stored": round(check["audio_stored_equal"] / check["audio_units"], 6)
            if check["audio_units"]
            else None,
        },
        "live": round(check["stored_live"] / captured, 6) if captured else 0.0,
        "stored": round(check["stored_equal"] / check["robot_units"], 6)
        if check["robot_units"]
        else 0.0,
        "sent_over_200ms_after_capture": round(CAMERAS * slow_sets / captured, 6)
        if captured
        else 0.0,
        "server_queue_over_100ms": round(backlog.over_100ms / sockets, 6),
        "server_queue_over_200ms": round(backlog.over_200ms / sockets, 6),
        "check": check,
        "frames_uploaded": metric("telemed_frames_uploaded_total"),  # new units, from spools
        "units_resent_by_robots": total("units_uploaded"),  # duplicates included
        "metrics": {
            "frames_received_live": metric("telemed_frames_received_live_total"),
            "frames_received_late": metric("telemed_frames_received_late_total"),
            "frames_uploaded": metric("telemed_frames_uploaded_total"),
            "frames_stored": metric("telemed_frames_stored_total"),
            "frames_duplicate": metric("telemed_frames_duplicate_total"),
            "frames_refused": metric("telemed_frames_refused_total"),
            "packets_repaired": metric("telemed_packets_repaired_total"),
            "segments": metric("telemed_segments_total"),
            "visits_held_after": int(after.get("telemed_visits", 0)),
        },
        "complete": all(r["result"].get("complete") for r in robots),
        "failures": [
            r["failure"] or r["result"].get("error")
            for r in robots
            if r["failure"] or r["result"].get("error")
        ],
        "reconnects": sum(max(0, r["stream_opens"] // (CAMERAS + 1) - 1) for r in robots),
        "rtx_packets": total("rtx_packets"),
        "nacks_received": total("nacks_received"),
        "key_frame_requests": total("key_frame_requests"),
        "ack_ms_p99_worst_robot": acks[-1] if acks else None,
        "ack_ms_p50": sorted(r["ack_ms"]["p50"] or 0 for r in robots)[len(robots) // 2],
        "sets_late_over_50ms": total("sets_late_over_50ms"),
        "set_lateness_ms_max": max((r["set_lateness_ms"]["max"] or 0) for r in robots),
        "wall_s": round(wall, 2),
        "server_cpu_cores": round(server_cpu / wall, 3),
        "server_cpu_ms_per_s_per_stream": round(1000 * server_cpu / wall / streams, 1),
        "loadgen_cpu_cores": round(gen["cpu_s"] / gen["wall_s"], 3),
        "loadgen_cpu_ms_per_s_per_stream": round(1000 * gen["cpu_s"] / gen["wall_s"] / streams, 1),
        "machine_busy_cores": round(load["busy"] / wall, 3),
        "other_processes_cores": round(
            (load["busy"] - server_cpu - gen["cpu_s"] - load["orchestrator"] - load["admin"])
            / wall,
            3,
        ),  # fmt: skip
        "cpu_pressure": round(load["stall"] / wall, 3),
        "kernel": {
            "rtp_queue_max_bytes": backlog.max_socket,
            "rtp_queue_max_ms": round(queue_ms, 1),
            "rtp_queues_max_total_bytes": backlog.max_total,
            "samples": backlog.samples,
            "samples_any_queue_over_64KiB": backlog.busy_samples,
            "server_socket_drops": sum(backlog.drops.values()),
            "udp_rcvbuf_errors_machine": rcvbuf_errors,
        },
        "per_robot": robots,
    }
    fig["holds"] = bool(
        fig["live"] >= LIVE_MUST
        and check["stored_equal"] == check["robot_units"]
        and check["robot_units"] == captured
        and check["audio_stored_equal"] == check["audio_units"] > 0
        and fig["complete"]
    )
    return fig


#: Payload bytes per byte of receive-queue memory (measured at start-up, see _truesize).
_PAYLOAD_SHARE = 0.5


def _pyspy() -> str | None:
    near = Path(sys.executable).parent / "py-spy"
    return str(near) if near.exists() else shutil.which("py-spy")


#: Profile buckets: the first whose pattern matches a frame, looking from the leaf up.
BUCKETS = (
    ("SRTP (AES-GCM, key derivation)", r"shared/protocol/srtp\.py|pylibsrtp/|cryptography/"),
    ("FEC", r"shared/protocol/fec\.py"),
    ("jitter buffer", r"shared/protocol/jitter\.py"),
    ("NACK / RTCP / RTP parsing", r"shared/protocol/(nack|rtcp|rtp|rtx|payload|stats|sync)\.py"),
    ("receiver session (other)", r"shared/protocol/session\.py"),
    ("UDP sockets, media shell", r"shared/net/(udp|media)\.py"),
    ("sealing (AES-GCM of segments)", r"file_server/storage/sealing\.py"),
    ("storage put (write, fsync)", r"file_server/storage/(local|s3)\.py"),
    ("database (SQLAlchemy, aiosqlite, asyncpg)", r"sqlalchemy/|aiosqlite/|asyncpg/|sqlite3/"),
    ("recorder (buffers, SHA-256, rows)", r"file_server/recorder\.py"),
    ("ingest (units, counts)", r"file_server/ingest\.py"),
    (
        "control channel, uploads, metrics (HTTP/WebSocket)",
        r"file_server/(control|app|api/|metrics)|shared/api/|websockets/|uvicorn/|starlette/|"
        r"fastapi/|h11/|httptools|prometheus_client/|shared/protocol/control\.py|pydantic",
    ),
    ("asyncio event loop (callbacks, transports)", r"asyncio/|uvloop"),
    ("thread pool plumbing", r"concurrent/futures|threading\.py"),
)


IDLE = "waiting for work or the GIL (worker queue get)"
EPOLL = "epoll_wait and re-taking the GIL after it"
#: py-spy's sampling rate (Hz) of the profiled run.
PROFILE_RATE = 100


def _idle_leaves() -> re.Pattern[str]:
    """Leaf frames of threads blocked on their work queues (a C call with no Python frame
    below): ``ThreadPoolExecutor``'s ``work_queue.get`` and aiosqlite's ``tx.get()``. py-spy
    counts a thread there as active while it waits to take the GIL back."""
    import concurrent.futures.thread as pool

    lines = {"concurrent/futures/thread.py": _lines_with(pool.__file__, "work_queue.get")}
    with contextlib.suppress(ImportError):
        import aiosqlite.core

        lines["aiosqlite/core.py"] = _lines_with(aiosqlite.core.__file__, "tx.get()")
    alts = [
        f"{re.escape(path)}:({'|'.join(map(str, nums))})\\)$"
        for path, nums in lines.items()
        if nums
    ]
    return re.compile("|".join(alts) or "$^")


def _lines_with(path: str, text: str) -> list[int]:
    with contextlib.suppress(OSError):
        return [i for i, ln in enumerate(Path(path).read_text().splitlines(), 1) if text in ln]
    return []


def _thread_group(frame: str) -> str:
    """py-spy's ``thread (TID): NAME`` frame -> which of the server's threads it is."""
    name = frame.partition("): ")[2]
    if name == "MainThread":
        return "event loop (main thread)"
    if name.startswith("asyncio_"):
        return "to_thread workers (sealing, object puts)"
    if "_connection_worker_thread" in name:
        return "aiosqlite connection thread"
    return "other threads"


def profile_summary(raw: str, seconds: float) -> dict[str, Any]:
    """py-spy ``--format raw --threads`` (collapsed stacks) -> per thread group, the share of
    wall time it was sampled active and where (buckets, leaf functions)."""
    patterns = [(name, re.compile(p)) for name, p in BUCKETS]
    idle, epoll = _idle_leaves(), re.compile(r"(^|\.)select \(.*selectors\.py:\d+\)$")
    groups: dict[str, dict[str, int]] = {}
    leaves: dict[str, dict[str, int]] = {}
    tids: dict[str, set[str]] = {}
    total = 0
    for line in raw.splitlines():
        stack, _, n = line.rpartition(" ")
        if not stack or not n.isdigit():
            continue
        frames = stack.split(";")
        group = "other threads"
        if frames[0].startswith("thread ("):
            group = _thread_group(frames[0])
            tids.setdefault(group, set()).add(frames[0].partition(")")[0])
            frames = frames[1:] or frames
        total += int(n)
        bucket = "other"
        if idle.search(frames[-1]):
            bucket = IDLE
        elif epoll.search(frames[-1]):
            bucket = EPOLL
        else:
            for frame in reversed(frames):
                hit = next((name for name, rx in patterns if rx.search(frame)), None)
                if hit is not None:
                    bucket = hit
                    break
            leaf = re.sub(r" \(.*?:\d+\)$", "", frames[-1]) + " " + _where(frames[-1])
            into = leaves.setdefault(group, {})
            into[leaf] = into.get(leaf, 0) + int(n)
        counts = groups.setdefault(group, {})
        counts[bucket] = counts.get(bucket, 0) + int(n)
    out: dict[str, Any] = {"samples": total, "rate_hz": PROFILE_RATE, "threads": {}}
    possible = PROFILE_RATE * seconds
    for group, counts in sorted(groups.items(), key=lambda kv: -sum(kv[1].values())):
        active = sum(counts.values())
        busy = active - counts.get(IDLE, 0) - counts.get(EPOLL, 0)
        out["threads"][group] = {
            "threads": len(tids.get(group, ())) or None,
            "active_of_wall": round(active / possible / max(1, len(tids.get(group, ()))), 3),
            "busy_of_wall": round(busy / possible / max(1, len(tids.get(group, ()))), 3),
            "share": {
                k: round(v / active, 4) for k, v in sorted(counts.items(), key=lambda kv: -kv[1])
            },  # fmt: skip
            "top_leaf_functions": [
                [k, round(v / active, 4)]
                for k, v in sorted(leaves.get(group, {}).items(), key=lambda kv: -kv[1])[:12]
            ],
        }
    return out


def _where(frame: str) -> str:
    m = re.search(r"\(([^()]*?)(?::\d+)?\)$", frame)
    if not m:
        return ""
    path = m.group(1)
    for marker in ("site-packages/", "lib/python3"):
        if marker in path:
            path = path.split(marker, 1)[1]
    return f"({path.removeprefix('/work/main/')})"


# --- storage --------------------------------------------------------------------------


def _dd(args: list[str]) -> float:
    """Seconds dd itself reports for one copy."""
    proc = subprocess.run(["dd", *args], capture_output=True, text=True, check=True)  # noqa: S603, S607
    m = re.search(r"copied, ([0-9.eE+-]+) s", proc.stderr)
    if m is None:
        raise RuntimeError(f"cannot read dd's report: {proc.stderr.strip()[-200:]}")
    return float(m.group(1))


def _anchors(folder: Path, size: int, count: int) -> dict[str, dict[str, float]]:
    """``dd conv=fsync`` and Python write + fsync of ``count`` files of ``size`` bytes."""
    folder.mkdir(parents=True, exist_ok=True)
    bs = min(size, 1 << 20)
    blocks = max(1, size // bs)
    t_write = t_read = 0.0
    for i in range(count):
        f = folder / f"dd-{i}"
        t_write += _dd(["if=/dev/zero", f"of={f}", f"bs={bs}", f"count={blocks}", "conv=fsync"])
    for i in range(count):
        t_read += _dd([f"if={folder / f'dd-{i}'}", "of=/dev/null", f"bs={bs}"])
    payload = os.urandom(size)
    t0 = time.perf_counter()
    for i in range(count):
        with open(folder / f"py-{i}", "wb") as out:
            out.write(payload)
            out.flush()
            os.fsync(out.fileno())
    t1 = time.perf_counter()
    for i in range(count):
        if (folder / f"py-{i}").read_bytes() != payload:
            raise RuntimeError("a plain file read back differs")
    t2 = time.perf_counter()
    shutil.rmtree(folder)
    total = size * count / MB
    return {
        "dd conv=fsync": {"write_MBps": total / t_write, "read_MBps": total / t_read},
        "python write+fsync": {"write_MBps": total / (t1 - t0), "read_MBps": total / (t2 - t1)},
    }


async def _stores(root: Path, plan: list[tuple[int, int]]) -> dict[str, dict[int, Any]]:
    from aiobotocore.session import get_session
    from moto.server import ThreadedMotoServer

    from file_server.storage.local import LocalVolume
    from file_server.storage.s3 import S3Store
    from file_server.storage.throughput import measure_write_read

    out: dict[str, dict[int, Any]] = {"local volume (sealed)": {}, "S3 on moto (sealed)": {}}
    local = LocalVolume(root / "volume")
    try:
        for size, count in plan:
            out["local volume (sealed)"].update(
                await measure_write_read(local, [size], count=count)
            )
    finally:
        await local.aclose()
    logging.getLogger("werkzeug").setLevel(logging.ERROR)  # moto's request log
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    try:
        host, port = server.get_host_and_port()
        url = f"http://{host}:{port}"
        creds = {"aws_access_key_id": "bench", "aws_secret_access_key": "bench"}
        async with get_session().create_client(
            "s3", endpoint_url=url, region_name="us-east-1", **creds
        ) as s3:
            await s3.create_bucket(Bucket="telemed-bench")
            out["S3 on moto (raw aiobotocore)"] = {
                size: await _raw_s3(s3, size, count) for size, count in plan
            }
        store = S3Store("telemed-bench", url, "us-east-1", "bench", "bench", prefix="bench")
        try:
            for size, count in plan:
                out["S3 on moto (sealed)"].update(
                    await measure_write_read(store, [size], count=count)
                )
        finally:
            await store.aclose()
    finally:
        server.stop()
    return out


async def _raw_s3(s3: Any, size: int, count: int) -> dict[str, float]:
    """The anchor of the S3 store: the same client's plain PutObject / GetObject of
    ``count`` unsealed objects of ``size`` bytes on the same server."""
    payload = os.urandom(size)
    keys = [f"raw/{size}-{i}" for i in range(count)]
    await s3.put_object(Bucket="telemed-bench", Key="raw/warm-up", Body=b"x")
    t0 = time.perf_counter()
    for key in keys:
        await s3.put_object(Bucket="telemed-bench", Key=key, Body=payload)
    t1 = time.perf_counter()
    for key in keys:
        resp = await s3.get_object(Bucket="telemed-bench", Key=key)
        async with resp["Body"] as body:
            if await body.read() != payload:
                raise RuntimeError("an S3 object read back differs")
    t2 = time.perf_counter()
    for key in keys:
        await s3.delete_object(Bucket="telemed-bench", Key=key)
    total = size * count / MB
    return {"write_MBps": total / (t1 - t0), "read_MBps": total / (t2 - t1)}


def storage(root: Path, plan: list[tuple[int, int]]) -> dict[str, Any]:
    """Write and read MB/s per (size, count), our stores beside dd and plain files."""
    rows: dict[str, dict[str, dict[str, float]]] = {}
    for size, count in plan:
        for name, fig in _anchors(root / "anchors", size, count).items():
            rows.setdefault(name, {})[str(size)] = {k: round(v, 1) for k, v in fig.items()}
    for name, by_size in asyncio.run(_stores(root, plan)).items():
        for size, fig in by_size.items():
            rows.setdefault(name, {})[str(size)] = {
                "write_MBps": round(fig["write_MBps"], 1),
                "read_MBps": round(fig["read_MBps"], 1),
            }
    return {
        "filesystem": _filesystem(root),
        "plan": [{"bytes": s, "objects": c} for s, c in plan],
        "MBps": rows,
    }


# --- records --------------------------------------------------------------------------


async def _records_on(url: str, shapes: list[tuple[int, int]], seconds: float) -> dict[str, Any]:
    import hashlib

    from file_server.recorder import Recorder, StreamBuffer, Unit, utc
    from file_server.storage.local import LocalVolume
    from shared.db import (
        Encounter,
        EncounterStatus,
        MediaKind,
        MediaSegment,
        Patient,
        Robot,
        Role,
        User,
    )
    from shared.db.engine import make_engine, make_sessionmaker
    from shared.db.migrate import upgrade

    await upgrade(url)
    engine = make_engine(url)
    out: dict[str, Any] = {}
    try:
        sessions = make_sessionmaker(engine)
        async with sessions() as db:
            doc = User(username="dr", display_name="Dr", role=Role.physician, password_hash="-")  # noqa: S106
            nurse = User(username="nu", display_name="Nu", role=Role.nurse, password_hash="-")  # noqa: S106
            patient = Patient(identifier="MRN-1", family_name="B", given_name="P")
            robot = Robot(
                serial_number="R-1",
                display_name="R",
                secret_hash="-",  # noqa: S106
                device_key_sealed=b"-",
            )
            db.add_all([doc, nurse, patient, robot])
            await db.flush()
            visit = Encounter(
                robot_id=robot.id,
                patient_id=patient.id,
                practitioner_id=doc.id,
                nurse_id=nurse.id,
                status=EncounterStatus.in_progress,
                period_start=utc(time.time()),
            )
            db.add(visit)
            await db.commit()
            visit_id = visit.id
        with tempfile.TemporaryDirectory() as tmp:
            rec = Recorder(sessions, LocalVolume(Path(tmp)), os.urandom(32), _noop, _noop)
            sequence: dict[str, int] = {}
            index: dict[str, int] = {}
            digest = hashlib.sha256(b"unit").hexdigest()
            data = b"\0" * 16_667  # a 4 Mbit/s, 30 fps unit (only its length is indexed)

            def batch(segments: int, frames: int) -> list[tuple[Any, list[Any], Any]]:
                written = []
                now = time.time()
                for s in range(segments):
                    stream = f"camera-{s % 4 + 1}-{s // 4}"
                    seq = sequence[stream] = sequence.get(stream, 0) + 1
                    first = index.get(stream, 0)
                    index[stream] = first + frames
                    units = [
                        Unit(first + i, data, i == 0, utc(now + i / FPS), i * 3000, True, digest)
                        for i in range(frames)
                    ]
                    buf = StreamBuffer(visit_id, stream, MediaKind.video, "synthetic")
                    seg = MediaSegment(
                        id=uuid.uuid4(),
                        encounter_id=visit_id,
                        kind=MediaKind.video,
                        stream=stream,
                        sequence=seq,
                        codec="synthetic",
                        container="tso",
                        starts_at=units[0].captured_at,
                        ends_at=units[-1].captured_at,
                        storage_key=f"visits/{visit_id}/{stream}/{seq:08d}.tso",
                        size_bytes=len(data) * frames,
                        sha256=digest,
                    )
                    written.append((buf, units, seg))
                return written

            for segments, frames in shapes:
                await rec._index(batch(segments, frames))  # warm-up
                rows = commits = 0
                busy = 0.0
                end = time.perf_counter() + seconds
                while time.perf_counter() < end:
                    written = batch(segments, frames)
                    t = time.perf_counter()
                    await rec._index(written)
                    busy += time.perf_counter() - t
                    rows += segments * frames
                    commits += 1
                out[f"{segments}x{frames}"] = {
                    "segments_per_batch": segments,
                    "frames_per_segment": frames,
                    "batches": commits,
                    "rows_per_s": round(rows / busy),
                    "batches_per_s": round(commits / busy, 1),
                    "ms_per_batch": round(1000 * busy / commits, 2),
                }
    finally:
        await engine.dispose()
    return out


async def _noop(*_: Any) -> None:
    return None


@contextlib.contextmanager
def pg_database(admin_url: str) -> Iterator[str]:
    """A fresh PostgreSQL database on the server of ``admin_url``; dropped afterwards."""
    import asyncpg

    name = f"telemed_bench_{uuid.uuid4().hex[:8]}"
    dsn = admin_url.replace("postgresql+asyncpg", "postgresql")

    async def execute(sql: str) -> None:
        conn = await asyncpg.connect(dsn, timeout=10)
        try:
            await conn.execute(sql)
        finally:
            await conn.close()

    asyncio.run(execute(f'CREATE DATABASE "{name}"'))
    try:
        yield f"{admin_url.rpartition('/')[0]}/{name}"
    finally:
        asyncio.run(execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)'))


def _pg_version(admin_url: str) -> str | None:
    import asyncpg

    async def ask() -> str:
        conn = await asyncpg.connect(admin_url.replace("postgresql+asyncpg", "postgresql"))
        try:
            return str(await conn.fetchval("SHOW server_version"))
        finally:
            await conn.close()

    try:
        return asyncio.run(ask())
    except (OSError, asyncpg.PostgresError):
        return None


def records(
    root: Path, postgres_url: str, shapes: list[tuple[int, int]], seconds: float
) -> dict[str, Any]:
    out: dict[str, Any] = {}
    path = root / "records.db"
    out["sqlite"] = asyncio.run(_records_on(f"sqlite+aiosqlite:///{path}", shapes, seconds))
    if _pg_version(postgres_url) is None:
        out["postgresql"] = {"skipped": f"no PostgreSQL answers at {postgres_url}"}
        return out
    with pg_database(postgres_url) as url:
        out["postgresql"] = asyncio.run(_records_on(url, shapes, seconds))
    return out


# --- the whole run --------------------------------------------------------------------


def run(
    *,
    robots: list[int],
    seconds: float,
    postgres_url: str,
    ingest_database: str,
    storage_plan: list[tuple[int, int]],
    record_shapes: list[tuple[int, int]],
    record_seconds: float,
    profile_robots: int,
    profile_seconds: float,
    disk_spool_robots: int,
    quiet_wait_s: float,
    out: Path,
    frame_at: bool = True,
) -> dict[str, Any]:
    """Ingest (N robots in turn, while the must holds past ``MUST_ROBOTS``), storage, records,
    the frame at a time of a stored 720p visit (:mod:`benchmarks.frame_at`); prints the
    tables and writes the JSON."""
    global _PAYLOAD_SHARE
    started = time.monotonic()
    report: dict[str, Any] = {
        "benchmark": "server",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine(),
    }
    report["machine"]["postgresql"] = _pg_version(postgres_url)
    _PAYLOAD_SHARE = 1200 / _truesize(1200)
    with tempfile.TemporaryDirectory(prefix="telemed-bench-server-") as tmp:
        root = Path(tmp)
        report["ingest"] = _ingest(
            root,
            robots,
            seconds,
            postgres_url,
            ingest_database,
            profile_robots,
            profile_seconds,
            disk_spool_robots,
            quiet_wait_s,
        )
        _print_ingest(report["ingest"])
        report["storage"] = storage(root / "storage", storage_plan)
        _print_storage(report["storage"])
        report["records"] = records(root, postgres_url, record_shapes, record_seconds)
        _print_records(report["records"])
    if frame_at:
        from benchmarks import frame_at as frames

        clip = Path(__file__).resolve().parents[2] / "shared" / "data" / "video" / "Megamind.avi"
        report["frame_at"] = frames.run(clip)
        frames.print_table(report["frame_at"])
    report["total_s"] = round(time.monotonic() - started, 1)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {out} ({report['total_s']} s)")
    return report


def _ingest(
    root: Path,
    robots: list[int],
    seconds: float,
    postgres_url: str,
    database: str,
    profile_robots: int,
    profile_seconds: float,
    disk_spool_robots: int,
    quiet_wait_s: float,
) -> dict[str, Any]:
    stack = contextlib.ExitStack()
    with stack:
        url = stack.enter_context(pg_database(postgres_url)) if database == "postgresql" else None
        h = Hospital(root, url, max_visits=sum(robots) + profile_robots + disk_spool_robots)
        # the robots' spools on tmpfs: see the module docstring (disk: one extra run)
        shm = Path("/dev/shm")  # noqa: S108 (a private mkdtemp under it)
        tmpfs = Path(stack.enter_context(tempfile.TemporaryDirectory(
            prefix="telemed-bench-spools-", dir=shm if shm.is_dir() else None)))  # fmt: skip
        slot = iter(range(len(robots) + 2))
        t = time.monotonic()
        h.setup(max([*robots, profile_robots, disk_spool_robots]))
        h.start()
        setup_s = time.monotonic() - t
        points: list[dict[str, Any]] = []
        result: dict[str, Any] = {
            "database": database,
            "setup_s": round(setup_s, 1),
            "load_generator": "N VisitRun objects on one asyncio event loop in one process "
            "(python -m benchmarks.server loadgen)",
            "spools": f"{_filesystem(tmpfs)['type']} ({tmpfs.parent})",
            "source": SPEC,
            "deadline_ms": 200.0,
            "rtp_queue_payload_share": round(_PAYLOAD_SHARE, 3),
            "points": points,
        }

        def point(n: int, secs: float, spools: Path, profile: Path | None = None) -> Any:
            quiet = wait_quiet(quiet_wait_s) if quiet_wait_s > 0 else None
            fig = ingest_point(h, n, secs, next(slot), spools, profile=profile)
            fig["quiet_wait"] = quiet
            return fig

        try:
            for n in robots:
                if n > MUST_ROBOTS and points and not points[-1]["holds"]:
                    break
                fig = point(n, seconds, tmpfs / f"spools-{n}")
                shutil.rmtree(tmpfs / f"spools-{n}", ignore_errors=True)
                points.append(fig)
                _print_point(fig)
            if disk_spool_robots:
                disk = root / "spools-disk"
                fig = point(disk_spool_robots, seconds, disk)
                shutil.rmtree(disk, ignore_errors=True)
                fig["spools"] = _filesystem(root)["type"]
                result["disk_spools"] = fig
                print("spools on disk:", end=" ")
                _print_point(fig)
            spy = _pyspy()
            if profile_robots and spy:
                raw = root / "profile.txt"
                fig = point(profile_robots, profile_seconds, tmpfs / "spools-profile", raw)
                fig.pop("per_robot")
                prof = profile_summary(raw.read_text(), profile_seconds) if raw.exists() else {}
                result["profile"] = {
                    "robots": profile_robots,
                    "seconds": profile_seconds,
                    "tool": "py-spy record --rate 100 --threads --nonblocking",
                    "point": fig,
                    **prof,
                }
                _print_profile(result["profile"])
            elif profile_robots:
                result["profile"] = {"skipped": "py-spy is not installed (pip install py-spy)"}
        finally:
            h.stop()
            result["server_log_errors"] = [
                ln for ln in h.log("server").splitlines() if " ERROR " in ln
            ][:20]
        return result


# --- tables ---------------------------------------------------------------------------


def _print_point(p: dict[str, Any]) -> None:
    k = p["kernel"]
    print(
        f"{p['robots']:2d} robots {p['streams']:2d} streams: captured {p['frames_captured']:6d} "
        f"live {100 * p['live']:8.3f} % stored {100 * p['stored']:8.3f} % "
        f"(sent >200 ms late {100 * p['sent_over_200ms_after_capture']:.2f} %, queued "
        f">200 ms {100 * p['server_queue_over_200ms']:.2f} %) "
        f"{_audio_part(p.get('audio'))}"
        f"uploaded {p['frames_uploaded']:5d}  ack p50/p99 {p['ack_ms_p50']}/"
        f"{p['ack_ms_p99_worst_robot']} ms  queue max {k['rtp_queue_max_ms']} ms  "
        f"drops {k['server_socket_drops']}  cpu server {p['server_cpu_cores']:.2f} "
        f"({p['server_cpu_ms_per_s_per_stream']} ms/s/stream) loadgen "
        f"{p['loadgen_cpu_cores']:.2f} others {p['other_processes_cores']:.2f} "
        f"(PSI {p['cpu_pressure']:.2f})  {'holds' if p['holds'] else 'DOES NOT HOLD'}",
        flush=True,
    )


def _audio_part(audio: dict[str, Any] | None) -> str:
    if not audio or not audio.get("units"):
        return ""
    return (f"audio {audio['units']} units live {100 * audio['live']:.3f} % "
            f"stored {100 * audio['stored']:.3f} % ")  # fmt: skip


def _print_ingest(ingest: dict[str, Any]) -> None:
    print(f"ingest on {ingest['database']} (setup {ingest['setup_s']} s)")


def _print_profile(prof: dict[str, Any]) -> None:
    print(f"profile of the server at {prof['robots']} robots ({prof.get('samples')} samples):")
    for group, fig in prof.get("threads", {}).items():
        print(f"  {group}: active {100 * fig['active_of_wall']:.0f} % of wall time, "
              f"busy {100 * fig['busy_of_wall']:.0f} %")  # fmt: skip
        for name, share in list(fig["share"].items())[:8]:
            print(f"    {100 * share:5.1f} %  {name}")


def _print_storage(st: dict[str, Any]) -> None:
    sizes = [str(p["bytes"]) for p in st["plan"]]
    print(f"{'storage':<24}" + "".join(f"{int(s) / MB:>10g} MB w/r" for s in sizes))
    for name, by_size in st["MBps"].items():
        cells = "".join(
            f"{by_size[s]['write_MBps']:>8.0f}/{by_size[s]['read_MBps']:<8.0f}" for s in sizes
        )
        print(f"{name:<24}{cells}")


def _print_records(rec: dict[str, Any]) -> None:
    for backend, shapes in rec.items():
        if "skipped" in shapes:
            print(f"records {backend}: {shapes['skipped']}")
            continue
        cells = "  ".join(
            f"{k}: {v['rows_per_s']} rows/s ({v['ms_per_batch']} ms/batch)"
            for k, v in shapes.items()
        )
        print(f"records {backend}: {cells}")


if __name__ == "__main__":
    if sys.argv[1:] == ["loadgen"]:
        loadgen_main()
    else:
        raise SystemExit("usage: python -m benchmarks.server loadgen (telemed bench server)")
