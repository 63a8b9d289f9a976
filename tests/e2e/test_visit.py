"""A visit through the real processes: admin service, file server, robot daemon, physician CLI.

Every step goes through the `telemed` commands of ARCHITECTURE's service contract, on
loopback, with real UDP media sessions, TLS and the database (SQLite and PostgreSQL).
"""

from __future__ import annotations

import json
import os
import shutil
import statistics
import time
import uuid
from datetime import datetime
from pathlib import Path

import numpy as np
import pytest

from tests.e2e.hospital import DOCTOR_PW, Hospital, frames

pytestmark = pytest.mark.slow


def _physician(h: Hospital, tmp_path: Path) -> dict[str, str]:
    env = {"TELEMED_PASSWORD": DOCTOR_PW, "TELEMED_PHYSICIAN_HOME": str(tmp_path / "doc")}
    h.cli("physician", "login", "--url", h.server_url, "--user", "dr.e2e",
          "--ca-file", str(h.ca), env=env)  # fmt: skip
    return env


def _y4m_planes(path: Path) -> list[np.ndarray]:
    data = path.read_bytes()
    head, _, rest = data.partition(b"\n")
    tokens = head.split()
    w = int(next(t[1:] for t in tokens if t.startswith(b"W")))
    h = int(next(t[1:] for t in tokens if t.startswith(b"H")))
    body = rest.partition(b"\n")[2]
    y = np.frombuffer(body, np.uint8, w * h).reshape(h, w)
    return [y]


def test_booked_visit_end_to_end(tmp_path: Path, db_url: str) -> None:
    """Booking -> robot converges on nothing but its agenda -> four cameras streamed and
    stored once each -> distance measured -> the physician reads the visit and a frame."""
    h = Hospital(tmp_path, database_url=db_url)
    try:
        h.setup(robots=1)
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=5)
        result = h.robot_result(0)
        assert result["complete"] and result["frames_captured"] == result["frames_acknowledged"]
        visit = result["visit"]
        server, robot = h.manifests(visit)
        fs, fr = frames(server), frames(robot)
        assert sorted(fr) == ["audio", "camera-1", "camera-2", "camera-3", "camera-4"]
        assert fs == fr  # every unit once, byte for byte (SHA-256 over the encoder's unit)
        assert all(len(fr[f"camera-{i}"]) >= 60 for i in range(1, 5))  # 5 s at 15 fps
        # the synthetic voice: one Opus packet per 20 ms, numbered from 0 without a gap,
        # its capture times on the cameras' clock (steps of 20 ms but where the refreshed
        # clock-offset estimate moved, by a few ms on loopback)
        audio = next(s for s in server["streams"] if s["stream"] == "audio")["frames"]
        assert [f["index"] for f in audio] == list(range(len(audio))) and len(audio) >= 240
        times = [datetime.fromisoformat(f["captured_at"]).timestamp() for f in audio]
        steps = np.diff(times)
        assert np.all(np.abs(steps - 0.02) < 0.01), (steps.min(), steps.max())
        assert np.median(steps) == pytest.approx(0.02, abs=1e-4)
        cam = next(s for s in server["streams"] if s["stream"] == "camera-1")["frames"]
        first_video = datetime.fromisoformat(cam[0]["captured_at"]).timestamp()
        assert abs(times[0] - first_video) < 0.3  # both start with the capture
        env = _physician(h, tmp_path)
        shown = json.loads(h.cli("physician", "show", visit, env=env).stdout)
        distances = [d["distance_mm"] for d in shown["distance"]]
        assert distances and abs(statistics.median(distances) - 600.0) < 5.0
        assert all(d["interval_mm"][0] <= d["distance_mm"] <= d["interval_mm"][1]
                   for d in shown["distance"])  # fmt: skip
        # the visit's wound report: the analysis of the default ROI on a laser-off set
        assert len(shown["wound"]) == 1 and 100 < shown["wound"][0]["area_mm2"] < 5000
        out, mask = tmp_path / "f.y4m", tmp_path / "m.png"
        h.cli("physician", "frame", visit, "--camera", "2", "--index", "0", str(out),
              "--mask-out", str(mask), env=env)  # fmt: skip
        import cv2

        roi = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE)
        assert roi is not None and (roi > 127).mean() > 0.001  # frame 0 carries the exact ROI
        assert _y4m_planes(out)[0].shape == roi.shape
        import httpx

        metrics = httpx.get(h.server_url + "/metrics", verify=h.tls()).text
        stored = sum(len(v) for v in fs.values())
        assert f"telemed_frames_stored_total {float(stored)}" in metrics
        assert "MRN" not in metrics and "Doe" not in metrics
        assert "MRN-E2E-1" not in h.log("server") and "Doe" not in h.log("server")
    finally:
        h.stop()


@pytest.mark.parametrize("backend", ["sqlite"])
def test_server_killed_mid_visit(tmp_path: Path, db_url: str) -> None:
    """kill -9 of the file server during a visit and a restart: every unit the robot
    captured ends up stored once (what was acknowledged survived, the rest came from the
    spool), the scrub is clean; then one flipped bit is caught by scrub and by a read."""
    h = Hospital(tmp_path, database_url=db_url)
    try:
        h.setup(robots=1)
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=14)
        deadline = time.monotonic() + 60
        while "visit opened" not in h.log("robot-0") and time.monotonic() < deadline:
            time.sleep(0.2)
        time.sleep(4)
        h.kill("server")
        time.sleep(5)
        h.start_server()
        result = h.robot_result(0)
        assert result["complete"], result
        visit = result["visit"]
        server, robot = h.manifests(visit)
        assert frames(server) == frames(robot)
        assert "resumed" in h.log("robot-0")
        clean = h.cli("server", "scrub", "--workdir", str(h.workdir))
        report = json.loads(clean.stdout)
        assert report["objects"] > 0 and not report["corrupt"] and not report["missing"]
        h.stop()
        objects = sorted((p.stat().st_size, p) for p in (h.workdir / "storage").rglob("*.tso"))
        size, victim = objects[-1]
        with open(victim, "r+b") as fh:
            fh.seek(size // 2)
            byte = fh.read(1)
            fh.seek(size // 2)
            fh.write(bytes([byte[0] ^ 0x10]))
        bad = h.cli("server", "scrub", "--workdir", str(h.workdir), ok=False)
        assert bad.returncode == 3
        assert json.loads(bad.stdout)["corrupt"] == [
            str(victim.relative_to(h.workdir / "storage" / "objects"))
        ]
    finally:
        h.stop()


@pytest.mark.parametrize("backend", ["sqlite"])
def test_storage_full_refuses_cleanly(tmp_path: Path, db_url: str) -> None:
    """The volume reaching its reserve mid-visit: the server refuses further units and says
    so to the robot, which keeps them in its spool; nothing stored before is damaged; a new
    visit is refused while storage is below its floor."""
    h = Hospital(tmp_path, database_url=db_url)
    # The volume on a filesystem of its own (tmpfs), so that only the server's writes move
    # its free space (the robot's spool, the database and the logs stay in tmp_path).
    shm = Path("/dev/shm")  # noqa: S108 (a fresh 0700 folder of a random name: mkdir fails if taken)
    volume = shm / f"telemed-volume-{uuid.uuid4().hex}" if shm.is_dir() else tmp_path / "vol"
    volume.mkdir(mode=0o700)
    h.env["TELEMED_SERVER_STORAGE_URL"] = str(volume)
    free = os.statvfs(volume).f_bavail * os.statvfs(volume).f_frsize
    h.env["TELEMED_SERVER_STORAGE_RESERVE_BYTES"] = str(free - (512 << 10))
    h.env["TELEMED_SERVER_STORAGE_FLOOR_BYTES"] = str(free - (256 << 10))
    h.env["TELEMED_ROBOT_RETRY_S"] = "4"
    try:
        h.setup(robots=2)
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=8)
        proc = h.procs["robot-0"]
        assert proc.wait(300) == 4  # not everything acknowledged
        log = h.log("robot-0")
        assert "storage-full" in log
        visit = json.loads([ln for ln in log.splitlines() if ln.startswith("{")][-1])["visit"]
        server, robot = h.manifests(visit)
        fs, fr = frames(server), frames(robot)
        held = sum(len(v) for v in fs.values())
        assert 0 < held < sum(len(v) for v in fr.values())
        for stream, units in fs.items():  # what the server holds is what the robot sent
            assert set(units) <= set(fr[stream])
        report = json.loads(h.cli("server", "scrub", "--workdir", str(h.workdir)).stdout)
        assert not report["corrupt"] and not report["missing"]
        h.book(1)
        h.start_robot(1, seconds=2)
        assert h.procs["robot-1"].wait(120) != 0
        assert "storage-full" in h.log("robot-1")
    finally:
        h.stop()
        shutil.rmtree(volume, ignore_errors=True)


@pytest.mark.parametrize("backend", ["sqlite"])
def test_a_visit_past_its_quota_is_refused_and_keeps_what_it_stored(
    tmp_path: Path, db_url: str
) -> None:
    """The per-visit quota: past it the server refuses the visit's further units with
    ``quota`` (the robot keeps them in its spool); what was stored stays intact, and the
    next visit opens (the quota is the visit's, not the volume's)."""
    h = Hospital(tmp_path, database_url=db_url)
    h.env["TELEMED_SERVER_VISIT_QUOTA_BYTES"] = str(256 << 10)
    h.env["TELEMED_ROBOT_RETRY_S"] = "3"
    try:
        h.setup(robots=2)
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=5)
        assert h.procs["robot-0"].wait(300) == 4  # not everything acknowledged
        log = h.log("robot-0")
        assert "quota" in log
        visit = json.loads([ln for ln in log.splitlines() if ln.startswith("{")][-1])["visit"]
        server, robot = h.manifests(visit)
        fs, fr = frames(server), frames(robot)
        assert 0 < sum(len(v) for v in fs.values()) < sum(len(v) for v in fr.values())
        for stream, units in fs.items():
            assert set(units) <= set(fr[stream])
        report = json.loads(h.cli("server", "scrub", "--workdir", str(h.workdir)).stdout)
        assert not report["corrupt"] and not report["missing"]
        h.book(1)
        h.start_robot(1, seconds=1)
        h.procs["robot-1"].wait(120)
        assert "visit opened" in h.log("robot-1")
    finally:
        h.stop()
