"""`telemed demo` end to end: the whole hospital as processes on loopback (admin service, file
server, `telemed netem` on the Wi-Fi profile, the simulated robot, the physician's viewer),
the demo patient's two visits, and what a hospital would check of them.

- SQLite (the embedded default), ``--no-serve --json-out``: the report's JSON (two visits,
  every captured frame stored, distances within 2 mm and areas within 5 % of the
  simulator's truth, the second visit's wound smaller and less red, PAR > 0), the robot's
  and the server's manifests equal unit for unit, the audit trail verifying.
- PostgreSQL (``TELEMED_DATABASE_URL``), serving: the report, the viewer's link opened in
  headless Chromium showing the latest visit beside the previous one (a screenshot for the
  README under ``tests/artifacts/``), the live visit running, then Ctrl-C stopping every
  process.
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

from tests.e2e.hospital import CHEAP_ARGON, frames

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
DAYS_APART = 5.0


def _env(database_url: str | None = None) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TELEMED_")}
    env.update(CHEAP_ARGON)
    env["TELEMED_ADMIN_PASSWORD"] = "demo-e2e-admin-passphrase"
    env["TELEMED_DEMO_PASSWORD"] = "demo-e2e-staff-passphrase"
    if database_url:
        env["TELEMED_DATABASE_URL"] = database_url
    return env


def _telemed(*args: str, env: dict[str, str]) -> Any:
    r = subprocess.run([sys.executable, "-m", "shared.cli_entry", *args], capture_output=True,
                       text=True, env=env, timeout=120, check=False)  # fmt: skip
    assert r.returncode == 0, f"telemed {' '.join(args[:3])}: {r.stderr[-800:]}"
    return json.loads(r.stdout)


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
    assert any("every process stopped" in ln for ln in lines)
    for v in report["visits"]:  # every unit the robot captured, stored once, byte for byte
        server = _telemed("server", "manifest", v["id"], "--workdir", str(work), env=env)
        robot = _telemed("robot", "manifest", v["id"], "--workdir", str(work / "robot"), env=env)
        fs, fr = frames(server), frames(robot)
        assert fs == fr and sorted(fr) == ["audio", "camera-1", "camera-2", "camera-3", "camera-4"]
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
    proc = subprocess.Popen(  # noqa: S603
        [sys.executable, "-m", "shared.cli_entry", "demo", "--workdir", str(work),
         "--json-out", str(out)],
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
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)  # Ctrl-C
        try:
            rc = proc.wait(90)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            rc = proc.wait()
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
