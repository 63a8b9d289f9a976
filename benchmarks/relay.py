"""Benchmark ``relay``: the live relay's fan-out while robots ingest, on this machine.

The hospital of :mod:`benchmarks.server` (admin service and file server as processes on
loopback, TLS, the embedded SQLite database) and its load generator (N synthetic robots:
four 4 Mbit/s cameras at 30 fps and a voice each, the daemon's real visit logic). Beside
them, ONE viewer process (``python -m benchmarks.relay viewers``) signs in as the patient's
physician and, as each visit goes live, opens V viewers of it, each watching the four camera
streams (``GET /visits/{id}/live/camera-N``, a WebSocket over TLS): N x V x 4 subscriptions.

Per unit a viewer receives: its latency, capture to arrival (the header's ``captured_at``,
the robot's capture time on the server's clock, against the viewer's wall clock; one
machine, one clock). A viewer joins at the next key unit; from there on, every unit of the
stream that the robot captured counts: *on time* = received within 200 ms of capture; a
unit never received (skipped by the relay for a slow viewer, or lost) is not on time. The
recording's check is :mod:`benchmarks.server`'s: the server's manifest equal to the robots'.

The issue's must: each visit relayed to 2 viewers while 4 robots ingest, no frame lost in
the recording, >= 99.9 % of the frames at the (fast) viewers within 200 ms. Then viewers
per stream are raised (``--fanout``) at the must's robots until a viewer's share falls
below it: the fan-out this machine holds.
"""

from __future__ import annotations

import asyncio
import gc
import json
import os
import shutil
import ssl
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from benchmarks.server import (
    CAMERAS,
    LIVE_MUST,
    STAFF_PASSWORD,
    Hospital,
    _proc_cpu,
    _quantiles,
    ingest_point,
    machine,
    wait_quiet,
)

#: A unit is on time at a viewer within this long of its capture, seconds.
DEADLINE_S = 0.200
MUST_ROBOTS, MUST_VIEWERS = 4, 2


# --- the viewer process ------------------------------------------------------------------


async def _watch(url: str, token: str, tls: ssl.SSLContext, until: float) -> dict[str, Any]:
    """One subscription: ``[index, latency s, key, capture to relay queue s]`` per unit
    received (the last: the header's ``relayed_at``, when the server queued the unit for
    this viewer, so the latency splits into robot + ingest and send + viewer), skips,
    close."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    from shared.protocol import live

    units: list[list[Any]] = []
    skipped = 0
    close: int | None = None
    try:
        async with connect(url, ssl=tls, additional_headers={"Authorization": f"Bearer {token}"},
                           open_timeout=30, max_size=8 << 20) as ws:  # fmt: skip
            while time.monotonic() < until:
                try:
                    message = await asyncio.wait_for(ws.recv(), until - time.monotonic())
                except TimeoutError:
                    break
                now = time.time()
                if isinstance(message, bytes):
                    u = live.parse_unit(message)
                    units.append(
                        [u.index, now - u.captured_at, u.key, u.relayed_at - u.captured_at]
                    )
                else:
                    text = live.parse_text(message)
                    skipped += int(text.get("dropped", 0)) if text["type"] == "skipped" else 0
            close = ws.close_code
    except ConnectionClosed as exc:
        close = exc.rcvd.code if exc.rcvd is not None else None
    except OSError as exc:
        return {"units": units, "skipped": skipped, "close": None, "error": repr(exc)}
    return {"units": units, "skipped": skipped, "close": close}


def _visits(path: Path) -> list[str]:
    """The visit ids the load generator wrote so far (one per line, as each went live)."""
    return path.read_text().split() if path.exists() else []


async def _viewers(cfg: dict[str, Any]) -> dict[str, Any]:
    from physician_client.client import sign_in

    ca = cfg["ca_pem"]
    tls = ssl.create_default_context(cadata=ca)
    session = await sign_in(cfg["server_url"], cfg["username"], cfg["password"], ca_pem=ca)
    visits_file = Path(cfg["visits_file"])
    base = cfg["server_url"].replace("https://", "wss://")
    until = time.monotonic() + cfg["seconds"] + 90
    # the instrument must not add latency of its own: no full collections over the start-up
    # heap while units arrive (as the server and the robots, see file_server.cli)
    gc.collect()
    gc.freeze()
    print("READY", flush=True)
    t0, c0 = time.monotonic(), time.process_time()
    seen: list[str] = []
    tasks: dict[tuple[str, int, str], asyncio.Task[dict[str, Any]]] = {}
    while len(seen) < cfg["visits"] and time.monotonic() < until:
        for visit in await asyncio.to_thread(_visits, visits_file):
            if visit in seen:
                continue
            seen.append(visit)
            for viewer in range(cfg["viewers"]):
                for camera in range(1, CAMERAS + 1):
                    stream = f"camera-{camera}"
                    url = f"{base}/visits/{visit}/live/{stream}"
                    tasks[(visit, viewer, stream)] = asyncio.create_task(
                        _watch(url, session.access_token, tls, until)
                    )
        await asyncio.sleep(0.02)
    results = await asyncio.gather(*tasks.values())
    wall, cpu = time.monotonic() - t0, time.process_time() - c0
    return {
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "subscriptions": [
            {"visit": v, "viewer": i, "stream": s, **r}
            for (v, i, s), r in zip(tasks, results, strict=True)
        ],
    }


def viewers_main() -> None:
    """``python -m benchmarks.relay viewers`` (configuration in the environment)."""
    cfg = json.loads(os.environ["TELEMED_BENCH_VIEWERS"])
    out = asyncio.run(_viewers(cfg))
    Path(cfg["out"]).write_text(json.dumps(out))


class ViewerProcess:
    """The :class:`benchmarks.server.Watchers` of one ingest point: V viewers per visit."""

    def __init__(self, root: Path, viewers: int) -> None:
        self.root = root
        self.viewers = viewers
        self.visits_file = root / "visits.txt"
        self.visits_file.write_text("")
        self.proc: subprocess.Popen[str] | None = None
        self.cpu0 = 0.0

    def start(self, h: Hospital, robots: int, seconds: float) -> None:
        cfg = {
            "ca_pem": Path(h.ca).read_text(),
            "server_url": h.server_url,
            "username": "dr.bench",
            "password": STAFF_PASSWORD,
            "visits_file": str(self.visits_file),
            "visits": robots,
            "viewers": self.viewers,
            "seconds": seconds,
            "out": str(self.root / "viewers.json"),
        }
        env = {**h.env, "TELEMED_BENCH_VIEWERS": json.dumps(cfg)}
        env["PYTHONPATH"] = str(Path(__file__).resolve().parent.parent)
        self.proc = subprocess.Popen(  # noqa: S603 (our own interpreter and module)
            [sys.executable, "-m", "benchmarks.relay", "viewers"],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
            start_new_session=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline().strip()
        if line != "READY":
            _, err = self.proc.communicate(timeout=30)
            raise RuntimeError(f"viewer process failed: {line} {err.strip()[-1500:]}")
        self.cpu0 = _proc_cpu(self.proc.pid)

    def finish(self) -> dict[str, Any]:
        assert self.proc is not None
        _, err = self.proc.communicate(timeout=180)
        if self.proc.returncode != 0:
            raise RuntimeError(f"viewer process exit {self.proc.returncode}: {err[-1500:]}")
        return dict(json.loads((self.root / "viewers.json").read_text()))


# --- the figures -------------------------------------------------------------------------


def _robot_indices(spool_root: Path, robots: int) -> dict[str, dict[str, list[int]]]:
    """visit -> stream -> the indices the robot captured (its spool's manifest)."""
    from robot_client.spool import Spool

    out: dict[str, dict[str, list[int]]] = {}
    for i in range(robots):
        spool = Spool.open_metadata(spool_root / f"robot-{i}" / "spool")
        try:
            for capture in spool.captures():
                visit = spool.visit_of(capture)
                if visit is None:
                    continue
                manifest = spool.manifest(visit)
                out[visit] = {
                    s["stream"]: sorted(int(f["index"]) for f in s["frames"])
                    for s in manifest["streams"]
                }
        finally:
            spool.close()
    return out


def viewer_figures(
    watched: dict[str, Any], captured: dict[str, dict[str, list[int]]]
) -> dict[str, Any]:
    """Per viewer (its four streams together) and overall: units counted from the viewer's
    first unit of each stream on, received, on time, latency quantiles."""
    per_viewer: dict[tuple[str, int], dict[str, Any]] = {}
    for sub in watched["subscriptions"]:
        key = (sub["visit"], sub["viewer"])
        v = per_viewer.setdefault(key, {"visit": sub["visit"], "viewer": sub["viewer"],
                                        "counted": 0, "received": 0, "on_time": 0,
                                        "skipped": 0, "latencies": [], "errors": []})  # fmt: skip
        got = {int(u[0]): float(u[1]) for u in sub["units"]}
        if sub.get("error"):
            v["errors"].append(sub["error"])
        indices = captured.get(sub["visit"], {}).get(sub["stream"], [])
        if not got:
            v["counted"] += len(indices)  # never joined: every unit missed
            continue
        first = min(got)
        counted = [i for i in indices if i >= first]
        v["counted"] += len(counted)
        v["received"] += sum(i in got for i in counted)
        v["on_time"] += sum(got.get(i, DEADLINE_S + 1) <= DEADLINE_S for i in counted)
        v["skipped"] += int(sub["skipped"])
        v["latencies"].extend(got.values())
    viewers = []
    for v in per_viewer.values():
        lat = sorted(v.pop("latencies"))
        v["on_time_share"] = round(v["on_time"] / v["counted"], 6) if v["counted"] else 0.0
        v["latency_ms"] = _quantiles(lat)
        viewers.append(v)
    total = sum(v["counted"] for v in viewers)
    on_time = sum(v["on_time"] for v in viewers)
    return {
        "viewers": len(viewers),
        "subscriptions": len(watched["subscriptions"]),
        "units_counted": total,
        "units_on_time": on_time,
        "on_time_share": round(on_time / total, 6) if total else 0.0,
        "worst_viewer_share": min((v["on_time_share"] for v in viewers), default=0.0),
        "latency_ms": _quantiles(
            sorted(float(u[1]) for s in watched["subscriptions"] for u in s["units"])
        ),
        # capture -> the server queues it for the viewer (robot, link, ingest, relay offer)
        "to_relay_ms": _quantiles(
            sorted(float(u[3]) for s in watched["subscriptions"] for u in s["units"] if len(u) > 3)
        ),
        # relay queue -> arrival at the viewer (the pump, the WebSocket, TLS, the viewer's loop)
        "relay_to_viewer_ms": _quantiles(
            sorted(
                float(u[1]) - float(u[3])
                for s in watched["subscriptions"]
                for u in s["units"]
                if len(u) > 3
            )
        ),
        "viewer_process_cpu_cores": round(watched["cpu_s"] / watched["wall_s"], 3)
        if watched["wall_s"]
        else None,
        "per_viewer": viewers,
    }


def point(h: Hospital, root: Path, robots: int, viewers: int, seconds: float, slot: int,
          quiet_wait_s: float) -> dict[str, Any]:  # fmt: skip
    """One ingest point with ``viewers`` per visit: the ingest figures, the viewers', the must."""
    spools = root / f"spools-{robots}x{viewers}"
    work = root / f"viewers-{robots}x{viewers}"
    work.mkdir()
    quiet = wait_quiet(quiet_wait_s) if quiet_wait_s > 0 else None
    fig = ingest_point(h, robots, seconds, slot, spools, watchers=ViewerProcess(work, viewers))
    watched = fig.pop("viewers")
    fig.pop("per_robot")
    relay = viewer_figures(watched, _robot_indices(spools, robots))
    shutil.rmtree(spools, ignore_errors=True)
    holds = (
        fig["stored"] == 1.0
        and fig["check"]["stored_other"] == 0
        and relay["worst_viewer_share"] >= LIVE_MUST
    )
    return {"robots": robots, "viewers_per_visit": viewers, "quiet_wait": quiet,
            "relay": relay, "ingest": fig, "holds": holds}  # fmt: skip


def run(*, robots: int, viewers: list[int], seconds: float, quiet_wait_s: float,
        out: Path) -> dict[str, Any]:  # fmt: skip
    """The must's point, then more viewers per visit while it holds; prints, writes JSON."""
    started = time.monotonic()
    report: dict[str, Any] = {
        "benchmark": "relay",
        "machine": machine(),
        "deadline_ms": DEADLINE_S * 1000,
        "must": {"robots": MUST_ROBOTS, "viewers": MUST_VIEWERS, "on_time_share": LIVE_MUST},
        "points": [],
    }
    with tempfile.TemporaryDirectory(prefix="telemed-bench-relay-") as tmp:
        root = Path(tmp)
        h = Hospital(root, None, max_visits=robots * len(viewers))
        try:
            h.setup(robots)
            h.start()
            for slot, v in enumerate(viewers):
                p = point(h, root, robots, v, seconds, slot, quiet_wait_s)
                report["points"].append(p)
                _print(p)
                if not p["holds"]:
                    break
        finally:
            h.stop()
            report["server_log_errors"] = [
                ln for ln in h.log("server").splitlines() if " ERROR " in ln
            ][:20]
    report["total_s"] = round(time.monotonic() - started, 1)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=1) + "\n")
    print(f"wrote {out} ({report['total_s']} s)")
    return report


def _print(p: dict[str, Any]) -> None:
    r, i = p["relay"], p["ingest"]
    lat = r["latency_ms"]
    print(
        f"{p['robots']} robots x {p['viewers_per_visit']} viewers ({r['subscriptions']} "
        f"subscriptions): on time {100 * r['on_time_share']:.3f} % (worst viewer "
        f"{100 * r['worst_viewer_share']:.3f} %), latency p50/p99/max {lat['p50']}/{lat['p99']}/"
        f"{lat['max']} ms (capture to relay p99 {r['to_relay_ms']['p99']}, relay to viewer "
        f"p99 {r['relay_to_viewer_ms']['p99']}); recording live {100 * i['live']:.3f} % stored "
        f"{100 * i['stored']:.3f}"
        f" %; server {i['server_cpu_cores']:.2f} cores, viewers "
        f"{r['viewer_process_cpu_cores']} cores, others {i['other_processes_cores']:.2f}; "
        f"{'holds' if p['holds'] else 'fails'}"
    )


if __name__ == "__main__":
    if sys.argv[1:] == ["viewers"]:
        viewers_main()
    else:
        raise SystemExit("usage: python -m benchmarks.relay viewers (telemed bench relay)")
