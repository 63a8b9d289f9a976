"""`telemed demo` end to end: the whole hospital as processes on loopback (admin service, file
server, `telemed netem` on the Wi-Fi profile, the simulated robot, the physician's viewer),
the demo patient's two visits, and what a hospital would check of them.

- SQLite (the embedded default), ``--no-serve --json-out``: the report's JSON (two visits,
  every captured frame stored, distances within 2 mm and areas within 5 % of the
  simulator's truth, the second visit's wound smaller and less red, PAR > 0, the verdict
  "improvement"), the robot's and the server's manifests equal unit for unit, the exact
  ROI bit-exact end to end (below; the services started again on the demo's workdir), the
  audit trail verifying.
- PostgreSQL (``TELEMED_DATABASE_URL``), serving: the report, the viewer's link opened in
  headless Chromium showing the latest visit beside the previous one (a screenshot for the
  README under ``tests/artifacts/``), the live visit running, the exact ROI bit-exact end to
  end, then Ctrl-C stopping every process (the demo started with SIGINT ignored, as a
  script's background job is).

The exact ROI end to end: the robot's acceptance tap (``TELEMED_ROBOT_TAP_DIR``, which the
demo sets: :mod:`robot_client.tap`) holds the first two pictures per camera and visit whose
ROI the encoder coded exactly, as it was handed them; for each of one visit's (the SQLite
test the first visit's, the PostgreSQL test the second's), ``telemed physician frame
VISIT --camera N --index K OUT.y4m --mask-out ROI.png`` (signed in as the demo's physician)
must give the same Y samples under the mask and the same U, V samples under its 4:2:0 chroma
mask (a chroma sample whose 2x2 luma touch the ROI, as the lossless layer codes them).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from datetime import datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.e2e.hospital import CHEAP_ARGON, Hospital, frames

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
DAYS_APART = 5.0
STAFF_PASSWORD = "demo-e2e-staff-passphrase"  # noqa: S105 (the test's own)
CAMERAS = ["camera-1", "camera-2", "camera-3", "camera-4"]


def _env(database_url: str | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TELEMED_")}
    env.update(CHEAP_ARGON)
    env["TELEMED_ADMIN_PASSWORD"] = "demo-e2e-admin-passphrase"
    env["TELEMED_DEMO_PASSWORD"] = STAFF_PASSWORD
    if database_url:
        env["TELEMED_DATABASE_URL"] = database_url
    return env


def _telemed(*args: str, env: dict[str, str]) -> Any:
    r = subprocess.run([sys.executable, "-m", "shared.cli_entry", *args], capture_output=True,
                       text=True, env=env, timeout=120, check=False)  # fmt: skip
    assert r.returncode == 0, f"telemed {' '.join(args[:3])}: {r.stderr[-800:]}"
    return json.loads(r.stdout)


def _y4m_planes(path: Path) -> list[np.ndarray]:
    from shared.vision import y4m

    with path.open("rb") as fh:
        _header, pictures = y4m.read(fh)
        (planes,) = list(pictures)
    return [np.asarray(p) for p in planes]


def _physician(tmp_path: Path, server_url: str, ca: Path) -> dict[str, str]:
    """The environment of ``telemed physician`` signed in as the demo's physician (a sign-in
    of the test's own, beside the demo's viewer's)."""
    env = _env()
    env["TELEMED_PHYSICIAN_HOME"] = str(tmp_path / "physician-e2e")
    env["TELEMED_PHYSICIAN_USE_KEYRING"] = "0"
    env["TELEMED_PASSWORD"] = STAFF_PASSWORD
    _telemed("physician", "login", "--url", server_url, "--user", "dr.demo", "--ca-file",
             str(ca), env=env)  # fmt: skip
    return env


def _check_exact_roi(work: Path, visit: str, env: dict[str, str], out: Path) -> str:
    """The robot's tapped input pictures of ``visit`` (two per camera) against the
    physician's exported frames: the samples under the exact ROI equal; a summary line.
    (One visit per test: each ``telemed physician frame`` is a process start, seconds.)"""
    import cv2

    from shared.codec.lossy import chroma_mask

    out.mkdir(parents=True, exist_ok=True)
    found = sorted(
        (work / "robot" / "tap" / visit).glob("camera-*/*.y4m"),
        key=lambda p: (p.parent.name, int(p.stem)),
    )
    cameras: dict[str, list[int]] = {}
    for path in found:
        cameras.setdefault(path.parent.name, []).append(int(path.stem))
    assert sorted(cameras) == CAMERAS and all(len(k) == 2 for k in cameras.values()), found
    samples = {"Y": 0, "U": 0, "V": 0}
    for path in found:
        camera, index = path.parent.name.split("-")[1], path.stem
        frame, mask_png = out / f"{camera}-{index}.y4m", out / f"{camera}-{index}.png"
        got = _telemed("physician", "frame", visit, "--camera", camera, "--index", index,
                       str(frame), "--mask-out", str(mask_png), env=env)  # fmt: skip
        assert got["roi_exact"] is True, got
        gray = cv2.imread(str(mask_png), cv2.IMREAD_GRAYSCALE)
        assert gray is not None
        mask = np.asarray(gray > 127)
        robot, exported = _y4m_planes(path), _y4m_planes(frame)
        assert [p.shape for p in robot] == [p.shape for p in exported]
        assert mask.shape == robot[0].shape and mask.any(), (path, int(mask.sum()))
        chroma = chroma_mask(mask)
        for plane, a, b in zip("YUV", robot, exported, strict=True):
            under = mask if plane == "Y" else chroma
            bad = int(np.count_nonzero(a[under] != b[under]))
            assert bad == 0, f"camera {camera} frame {index}: {bad} {plane} samples differ"
            samples[plane] += int(under.sum())
    shown = ", ".join(f"{c} {k}" for c, k in cameras.items())
    return (f"exact ROI bit-exact end to end, visit {visit}: {len(found)} frames ({shown}), "
            f"{sum(samples.values())} samples compared (Y {samples['Y']}, U {samples['U']}, "
            f"V {samples['V']})")  # fmt: skip


def _check_report(report: dict[str, Any]) -> None:
    visits = report["visits"]
    assert len(visits) == 2
    for v in visits:
        assert v["frames_captured"] >= 4 * 80  # 6 s of four cameras at 15 sets/s
        assert v["frames_stored"] == v["frames_captured"]
        assert abs(v["distance_mm"] - v["true_distance_mm"]) < 2.0, v
        low, high = v["interval_mm"]
        assert low <= v["distance_mm"] <= high
        assert abs(v["area_mm2"] - v["true_area_mm2"]) < 0.05 * v["true_area_mm2"], v
    first, second = visits
    assert second["true_area_mm2"] < first["true_area_mm2"]
    assert second["area_mm2"] < first["area_mm2"]  # and measured so
    assert second["infection_grade"] <= first["infection_grade"] and first["infection_grade"] >= 1
    apart = datetime.fromisoformat(second["started_at"].replace("Z", "+00:00")) - \
        datetime.fromisoformat(first["started_at"].replace("Z", "+00:00"))  # fmt: skip
    assert abs(apart.total_seconds() / 86400 - DAYS_APART) < 0.05  # the first one backdated
    assert report["par"] > 0 and report["area_change_mm2"] < 0
    assert report["trend"] == "improvement"
    assert report["predicted_healing_day"] > DAYS_APART
    assert report["viewer_url"].startswith("http://127.0.0.1:")


@pytest.mark.parametrize("backend", ["sqlite"])
def test_demo_no_serve_json(tmp_path: Path, backend: str) -> None:
    work, out = tmp_path / "demo", tmp_path / "report.json"
    env = _env()
    started = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "shared.cli_entry", "demo", "--workdir", str(work),
                        "--no-serve", "--json-out", str(out)], capture_output=True, text=True,
                       env=env, timeout=300, check=False)  # fmt: skip
    took = time.monotonic() - started
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    print(r.stdout)
    print(f"telemed demo --no-serve: {took:.1f} s")
    assert took < 300
    report = json.loads(out.read_text())
    _check_report(report)
    lines = r.stdout.splitlines()
    viewer = [ln for ln in lines if ln.startswith("viewer: ")]
    assert viewer == [f"viewer: {report['viewer_url']}"]
    assert any(ln.strip().startswith("change:") and ": improvement," in ln for ln in lines)
    assert any("every process stopped" in ln for ln in lines)
    for v in report["visits"]:  # every unit the robot captured, stored once, byte for byte
        server = _telemed("server", "manifest", v["id"], "--workdir", str(work), env=env)
        robot = _telemed("robot", "manifest", v["id"], "--workdir", str(work / "robot"), env=env)
        fs, fr = frames(server), frames(robot)
        assert fs == fr and sorted(fr) == ["audio", "camera-1", "camera-2", "camera-3", "camera-4"]
    # the services again on the demo's workdir (it stopped them), for the physician's export
    again = Hospital(tmp_path / "again")
    again.root.mkdir()
    again.workdir = work
    again.env = {**env, "TELEMED_SERVER_MEDIA_FIRST_PORT": str(again.media_first),
                 "TELEMED_SERVER_MEDIA_LAST_PORT": str(again.media_first + 39)}  # fmt: skip
    try:
        again.start_admin()
        again.start_server()
        started = time.monotonic()
        physician = _physician(tmp_path, again.server_url, work / "tls" / "ca.pem")
        first = report["visits"][0]["id"]  # the backdated one; the other test the second
        print(_check_exact_roi(work, first, physician, tmp_path / "exported"),
              f"({time.monotonic() - started:.1f} s)")  # fmt: skip
    finally:
        again.stop()
    audit = subprocess.run([sys.executable, "-m", "shared.cli_entry", "admin", "audit", "verify",
                            "--workdir", str(work)], capture_output=True, text=True, env=env,
                           timeout=120, check=False)  # fmt: skip
    assert audit.returncode == 0, audit.stdout[-500:] + audit.stderr[-500:]
    # a folder the demo did not make is refused, and left alone
    other = tmp_path / "mine"
    other.mkdir()
    (other / "keep.txt").write_text("not the demo's")
    refused = subprocess.run([sys.executable, "-m", "shared.cli_entry", "demo", "--workdir",
                              str(other), "--no-serve"], capture_output=True, text=True, env=env,
                             timeout=120, check=False)  # fmt: skip
    assert refused.returncode != 0 and "not a demo folder" in refused.stderr
    assert (other / "keep.txt").read_text() == "not the demo's"


def _pump(out: Any, lines: queue.Queue[str]) -> None:
    try:
        for line in out:
            lines.put(line.rstrip("\n"))
    except (OSError, ValueError):
        pass


def _wait_line(lines: queue.Queue[str], seen: list[str], start: str, limit: float,
               proc: subprocess.Popen[str] | None = None) -> str:  # fmt: skip
    end = time.monotonic() + limit
    while time.monotonic() < end:
        if proc is not None and proc.poll() is not None and lines.empty():
            err = proc.stderr.read() if proc.stderr else ""
            raise AssertionError(f"the demo exited {proc.returncode} before {start!r}: {err}")
        try:
            line = lines.get(timeout=1)
        except queue.Empty:
            continue
        seen.append(line)
        if line.startswith(start):
            return line
    raise AssertionError(f"no line {start!r} after {limit} s:\n" + "\n".join(seen[-40:]))


def _children(pid: int) -> list[int]:
    """The PIDs whose parent is ``pid`` (Linux ``/proc``)."""
    found = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue  # gone meanwhile
        if int(fields[1]) == pid:
            found.append(int(stat.parent.name))
    return found


def _canvas_rgb(page: Any, testid: str) -> np.ndarray:
    import base64

    import cv2

    url = page.evaluate(f"document.querySelector('[data-testid=\"{testid}\"]').toDataURL()")
    data = base64.b64decode(url.split(",", 1)[1])
    return np.asarray(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR))


@pytest.mark.browser
@pytest.mark.parametrize("backend", ["postgresql"])
def test_demo_serves_viewer_and_stops(tmp_path: Path, db_url: str) -> None:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    work, out = tmp_path / "demo", tmp_path / "report.json"
    # Started with SIGINT ignored, as a script's background job is (the shell sets SIG_IGN,
    # which exec keeps): the demo's Ctrl-C must stop it still.
    proc = subprocess.Popen(  # noqa: S603
        ["/bin/sh", "-c", 'trap "" INT; exec "$0" "$@"', sys.executable, "-m",
         "shared.cli_entry", "demo", "--workdir", str(work), "--json-out", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(db_url),
        start_new_session=True,
    )  # fmt: skip
    lines: queue.Queue[str] = queue.Queue()
    seen: list[str] = []
    assert proc.stdout is not None
    pump = threading.Thread(target=_pump, args=(proc.stdout, lines), daemon=True)
    pump.start()
    try:
        url = _wait_line(lines, seen, "viewer: ", 300, proc).split("viewer: ", 1)[1]
        assert any("(PostgreSQL)" in ln for ln in seen)
        report = json.loads(out.read_text())
        _check_report(report)
        assert report["viewer_url"] == url
        first, second = (v["id"] for v in report["visits"])
        _wait_line(lines, seen, "Serving;", 240, proc)  # the live visit runs
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM),
                                         args=["--no-sandbox", "--disable-gpu",
                                               "--disable-dev-shm-usage"])  # fmt: skip
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.set_default_timeout(60_000)
                page.goto(url)  # no sign-in: the link's one-time token, the patient opened
                live = page.locator('[data-testid="visit"][data-status="in-progress"]')
                live.wait_for()
                visit = page.locator(f'[data-testid="visit"][data-visit="{second}"]')
                visit.click()  # the second stored visit beside the first
                page.wait_for_selector(f'main[data-visit="{second}"]')
                page.wait_for_selector('[data-testid="current-view"][data-ready="1"]')
                page.wait_for_selector('[data-testid="previous-view"][data-ready="1"]')
                for testid in ("current-view", "previous-view"):
                    rgb = _canvas_rgb(page, testid)
                    assert rgb.shape[0] > 100 and float(rgb.std()) > 8.0, testid
                page.wait_for_selector('[data-testid="area-plot"] circle.point')
                distance = page.locator('[data-testid="distance"]').inner_text()
                assert "Current:" in distance and "Previous:" in distance
                ARTIFACTS.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / "demo-viewer.png"), full_page=True)
                assert first in {
                    p.get_attribute("data-visit")
                    for p in page.locator('[data-testid="area-plot"] circle.point').all()
                }
                assert errors == []
            finally:
                browser.close()
        started = time.monotonic()
        credentials = json.loads((work / "robot-credentials.json").read_text())
        physician = _physician(tmp_path, credentials["server_url"], work / "tls" / "ca.pem")
        print(_check_exact_roi(work, second, physician, tmp_path / "exported"),
              f"({time.monotonic() - started:.1f} s)")  # fmt: skip
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C
        try:
            rc = proc.wait(90)
        except subprocess.TimeoutExpired:
            children = _children(proc.pid)  # their own sessions: killpg(demo) misses them
            os.killpg(proc.pid, signal.SIGKILL)
            rc = proc.wait()
            for pid in children:  # never left running for the rest of the suite
                try:
                    os.killpg(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        pump.join(10)
        while not lines.empty():
            seen.append(lines.get())
        err = proc.stderr.read() if proc.stderr else ""
        for pipe in (proc.stdout, proc.stderr):
            if pipe:
                pipe.close()
    assert rc == 0, "\n".join(seen[-30:]) + err[-1500:]
    stopped = [ln for ln in seen if "every process stopped" in ln]
    assert stopped, "\n".join(seen[-30:])
    for name in ("robot-live", "viewer", "netem", "server", "admin"):
        assert f"{name} ok" in stopped[0], stopped[0]
    admin_url = json.loads((work / "robot-credentials.json").read_text())["admin_url"]
    with pytest.raises(httpx.HTTPError):  # nothing serves any more
        httpx.get(admin_url + "/health", verify=False, timeout=2)  # noqa: S501
