"""The physician's side end to end: the `telemed physician` commands and the viewer in a
real browser, against real services on loopback (admin service, file server, simulated
robots), following the README's section "The physician's viewer" step by step.

One hospital serves the whole module: two visits of one patient recorded by simulated robot
runs (the second one's previous visit is the first). The browser is Debian's headless
Chromium (``/usr/bin/chromium``) driven by Playwright; no browser is downloaded. Screenshots
of the side-by-side comparison and of the live visit go to ``tests/artifacts/``.
"""

from __future__ import annotations

import datetime as dt
import json
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from tests.e2e.hospital import DOCTOR_PW, Hospital

pytestmark = pytest.mark.slow

CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
OTHER_PW = "e2e-other-physician-passphrase"
#: Wound areas the test records for the two stored visits (mm^2), healing.
AREAS = (520.0, 430.0)


@dataclass
class Recorded:
    """The module's hospital and what it holds."""

    h: Hospital
    visits: list[str]  # oldest first
    patient: str


def _wait_log(h: Hospital, name: str, text: str, limit: float = 90) -> None:
    end = time.monotonic() + limit
    while text not in h.log(name):
        if time.monotonic() > end:
            raise AssertionError(f"{name}: no {text!r} after {limit} s: {h.log(name)[-1500:]}")
        time.sleep(0.2)


def _add_wound(h: Hospital, visit: str, area_mm2: float) -> None:
    """A wound measurement of the visit, as a physician records one (the admin API)."""
    tls = h.tls()
    token = httpx.post(f"{h.admin_url}/auth/token", verify=tls, data={
        "grant_type": "password", "username": "dr.e2e", "password": DOCTOR_PW}).json()  # fmt: skip
    auth = {"Authorization": f"Bearer {token['access_token']}"}
    view = httpx.get(f"{h.server_url}/visits/{visit}", headers=auth, verify=tls).json()
    start = dt.datetime.fromisoformat(view["visit"]["period_start"].replace("Z", "+00:00"))
    body = {"measured_at": (start + dt.timedelta(seconds=1)).isoformat(), "area_mm2": area_mm2,
            "method": "e2e fixture"}  # fmt: skip
    r = httpx.post(f"{h.admin_url}/visits/{visit}/wound-measurements", headers=auth, json=body,
                   verify=tls)  # fmt: skip
    assert r.status_code == 201, r.text


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Recorded]:
    root = tmp_path_factory.mktemp("physician")
    h = Hospital(root)
    try:
        h.setup(robots=3)
        w = ("--workdir", str(h.workdir))
        h.js("admin", "user", "add", "dr.other", "--role", "physician", "--name", "Dr Other", *w,
             env={"TELEMED_NEW_PASSWORD": OTHER_PW})  # fmt: skip
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=3)
        _wait_log(h, "robot-0", "visit opened")  # the second visit starts after the first
        h.book(1)
        h.start_robot(1, seconds=3)
        visits = [h.robot_result(i)["visit"] for i in (0, 1)]
        for visit, area in zip(visits, AREAS, strict=True):
            _add_wound(h, visit, area)
        yield Recorded(h, visits, h.ids["patient"])
    finally:
        h.stop()


def _env(home: Path, password: str = DOCTOR_PW) -> dict[str, str]:
    return {
        "TELEMED_PASSWORD": password,
        "TELEMED_PHYSICIAN_HOME": str(home),
        "PYTHON_KEYRING_BACKEND": "keyring.backends.fail.Keyring",  # the 0600 file
    }


def _login(h: Hospital, env: dict[str, str], user: str = "dr.e2e", hospital: str = "north") -> Any:
    """README step 1: sign in."""
    return h.js("physician", "login", "--url", h.server_url, "--user", user, "--ca-file",
                str(h.ca), "--hospital", hospital, env=env)  # fmt: skip


def _error(h: Hospital, env: dict[str, str], *args: str) -> str:
    r = h.cli("physician", *args, env=env, ok=False)
    assert r.returncode != 0 and r.stdout == "", r.stdout
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return lines[0]


# --- the command line ------------------------------------------------------------------------


def test_cli_lists_compares_and_comments(recorded: Recorded, tmp_path: Path) -> None:
    h, (v1, v2), patient = recorded.h, recorded.visits, recorded.patient
    env = _env(tmp_path / "doc")
    signed = _login(h, env)
    assert signed["hospital"] == "north" and signed["tokens_stored_in"] == "file"

    listed = h.js("physician", "patients", env=env)
    assert [(p["id"], p["hospital"]) for p in listed["patients"]] == [(patient, "north")]
    assert listed["errors"] == []
    visits = h.js("physician", "visits", patient, env=env)["visits"]
    assert [v["id"] for v in visits][:2] == [v2, v1]  # newest first
    assert {v["hospital"] for v in visits} == {"north"}
    assert v1 in [v["id"] for v in h.js("physician", "visits", env=env)["visits"]]

    compared = h.js("physician", "compare", v2, env=env)
    assert compared["current"]["visit"] == v2 and compared["previous"]["visit"] == v1
    for side, area in (("current", AREAS[1]), ("previous", AREAS[0])):
        s = compared[side]
        assert s["distance"] and s["wound"], side  # both visits' measurements
        d = s["distance_summary"]
        assert abs(d["distance_mm"] - 600.0) < 10 and d["interval_mm"][0] <= d["distance_mm"]
        assert any(w["area_mm2"] == area for w in s["wound"])
    change = compared["change"]["area_mm2"]
    assert change["current"] is not None and change["previous"] is not None
    assert change["change"] == pytest.approx(change["current"] - change["previous"])
    assert h.js("physician", "compare", v2, v1, env=env)["previous"]["visit"] == v1

    written = h.js("physician", "comment", v2, "Granulating well, smaller than last week.",
                   env=env)  # fmt: skip
    assert written["version"] >= 1
    r = subprocess.run([sys.executable, "-m", "shared.cli_entry", "physician", "comment", v2, "-"],
                       input="Second note\nfrom standard input", capture_output=True, text=True,
                       env={**h.env, **env}, timeout=120, check=False)  # fmt: skip
    assert r.returncode == 0, r.stderr
    comments = h.js("physician", "comments", v2, env=env)["comments"]
    bodies = [c["body"] for c in comments]
    assert bodies[-2:] == ["Granulating well, smaller than last week.",
                           "Second note\nfrom standard input"]  # fmt: skip
    assert [c["version"] for c in comments] == sorted(c["version"] for c in comments)

    assert "the comment is empty" in _error(h, env, "comment", v2, "   ")
    assert "PATIENT_ID must be a patient id" in _error(h, env, "visits", "nobody")


def test_cli_access_outage_and_expiry(recorded: Recorded, tmp_path: Path) -> None:
    """A physician outside the care team sees nothing of the patient; a second hospital's
    outage is listed, not fatal; an ended sign-in asks to log in again."""
    h, (_, v2), patient = recorded.h, recorded.visits, recorded.patient
    env = _env(tmp_path / "other", OTHER_PW)
    _login(h, env, user="dr.other")
    assert h.js("physician", "patients", env=env)["patients"] == []
    assert h.js("physician", "visits", env=env)["visits"] == []
    for args in (["visits", patient], ["show", v2], ["compare", v2], ["comments", v2],
                 ["comment", v2, "not mine"]):  # fmt: skip
        line = _error(h, env, *args)
        assert "HTTP 404" in line or "HTTP 403" in line, (args, line)
        assert "Doe" not in line and "MRN" not in line

    # a second hospital, now down: its entry points at a port nobody listens on
    _login(h, env, user="dr.other", hospital="south")
    index = tmp_path / "other" / "sessions.json"
    saved = json.loads(index.read_text())
    from tests.e2e.hospital import free_port

    saved["hospitals"]["south"]["server_url"] = f"https://127.0.0.1:{free_port()}"
    saved["hospitals"]["south"]["tokens"]["access_expires_at"] = time.time() - 1
    saved["hospitals"]["south"]["admin_url"] = f"https://127.0.0.1:{free_port()}"
    index.write_text(json.dumps(saved))
    every = h.js("physician", "patients", "--all", env=env)
    assert every["patients"] == []
    assert [(e["hospital"], e["kind"]) for e in every["errors"]] == [("south", "unreachable")]
    assert "cannot reach" in _error(h, env, "patients", "--hospital", "south")

    saved["hospitals"]["north"]["tokens"]["access_expires_at"] = time.time() - 1
    saved["hospitals"]["north"]["tokens"]["refresh_expires_at"] = time.time() - 1
    index.write_text(json.dumps(saved))
    line = _error(h, env, "patients", "--hospital", "north")
    assert "expired" in line and "telemed physician login" in line


# --- the viewer in a browser -----------------------------------------------------------------


def _pump(out: Any, lines: queue.Queue[str]) -> None:
    """Lines of the viewer's standard output into ``lines``, until it ends."""
    try:
        for line in out:
            lines.put(line)
    except (OSError, ValueError):
        pass  # closed


class Viewer:
    """``telemed physician view --no-browser`` as a child process (README step 2)."""

    def __init__(self, h: Hospital, env: dict[str, str]) -> None:
        self.proc = subprocess.Popen(  # noqa: S603
            [sys.executable, "-m", "shared.cli_entry", "physician", "view", "--no-browser"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env={**h.env, **env},
            start_new_session=True,
        )  # fmt: skip
        lines: queue.Queue[str] = queue.Queue()
        assert self.proc.stdout is not None
        out = self.proc.stdout
        self.reader = threading.Thread(target=_pump, args=(out, lines), daemon=True)
        self.reader.start()
        try:
            line = lines.get(timeout=60)
        except queue.Empty as exc:
            raise AssertionError(f"no viewer line: {self.close()}") from exc
        assert line.startswith("viewer: http://127.0.0.1:"), line
        self.url = line.split("viewer: ", 1)[1].strip()

    def close(self) -> str:
        """Stop the viewer; what it wrote on standard error."""
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGTERM)
            try:
                self.proc.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait()
        self.reader.join(10)
        err = self.proc.stderr.read() if self.proc.stderr is not None else ""
        for pipe in (self.proc.stdout, self.proc.stderr):
            if pipe is not None:
                pipe.close()
        return err


@pytest.fixture
def browser() -> Iterator[Any]:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as pw:
        args = ["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"]
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=args)
        try:
            yield b
        finally:
            b.close()


def _open_page(browser: Any, url: str) -> tuple[Any, list[str]]:
    """A tab on the viewer's link, and the script errors it raises."""
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.set_default_timeout(60_000)
    page.goto(url)
    return page, errors


def _canvas_rgb(page: Any, testid: str) -> np.ndarray:
    """The canvas' own pixels (RGB), read back through toDataURL."""
    url = page.evaluate(f"document.querySelector('[data-testid=\"{testid}\"]').toDataURL()")
    import base64

    data = base64.b64decode(url.split(",", 1)[1])
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    return np.asarray(bgr[:, :, ::-1])


def _shot(locator: Any, name: str) -> np.ndarray:
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    path = ARTIFACTS / name
    locator.screenshot(path=str(path))
    return np.asarray(cv2.imread(str(path), cv2.IMREAD_COLOR))


def _not_blank(rgb: np.ndarray, what: str) -> None:
    assert rgb.ndim == 3 and rgb.shape[0] > 100 and rgb.shape[1] > 100, (what, rgb.shape)
    assert float(rgb.std()) > 8.0, f"{what} looks blank (std {rgb.std():.1f})"
    assert float(rgb.mean()) > 20.0, f"{what} looks black (mean {rgb.mean():.1f})"


@pytest.mark.browser
def test_viewer_compares_two_visits(recorded: Recorded, tmp_path: Path, browser: Any) -> None:
    h, (v1, v2), patient = recorded.h, recorded.visits, recorded.patient
    env = _env(tmp_path / "doc")
    _login(h, env)  # README step 1
    viewer = Viewer(h, env)  # README step 2
    try:
        page, errors = _open_page(browser, viewer.url)
        # README step 3: the patient, marked by hospital; the newest visit beside the previous
        row = page.locator(f'[data-testid="patient"][data-patient="{patient}"]')
        assert row.get_attribute("data-hospital") == "north"
        row.click()
        page.wait_for_selector(f'main[data-visit="{v2}"]')
        page.wait_for_selector('[data-testid="current-view"][data-ready="1"]')
        page.wait_for_selector('[data-testid="previous-view"][data-ready="1"]')
        current = _canvas_rgb(page, "current-view")
        previous = _canvas_rgb(page, "previous-view")
        _not_blank(current, "current view")
        _not_blank(previous, "previous view")
        index = page.locator('[data-testid="current-view"]').get_attribute("data-index")
        exported = tmp_path / "f.png"
        h.cli("physician", "frame", v2, "--camera", "1", "--index", str(index), str(exported),
              env=env)  # fmt: skip
        server_rgb = cv2.imread(str(exported), cv2.IMREAD_COLOR)[:, :, ::-1]
        assert current.shape == server_rgb.shape
        assert float(np.abs(current.astype(int) - server_rgb.astype(int)).mean()) < 1.0
        _not_blank(_shot(page.locator(".views"), "viewer-side-by-side.png"), "screenshot")

        # aligned on the wound, then the difference
        page.select_option('[data-testid="mode-select"]', "registered")
        page.wait_for_selector('[data-testid="previous-view"][data-mode="registered"]')
        reg = json.loads(page.locator('[data-testid="previous-view"]').get_attribute(
            "data-registration"))  # fmt: skip
        assert reg["method"].startswith("roi-centroid") and abs(reg["dx"]) < 20
        _not_blank(_canvas_rgb(page, "previous-view"), "registered previous view")
        _shot(page.locator(".views"), "viewer-registered.png")
        page.select_option('[data-testid="mode-select"]', "difference")
        page.wait_for_selector('[data-testid="previous-view"][data-mode="difference"]')
        _shot(page.locator(".views"), "viewer-difference.png")
        page.select_option('[data-testid="mode-select"]', "side")

        # the distance and its interval; one point per visit in the area plot
        distance = page.locator('[data-testid="distance"]').inner_text()
        assert "Current:" in distance and "Previous:" in distance and "interval [" in distance
        page.wait_for_selector('[data-testid="area-plot"] circle.point')
        with_wound = [v["id"] for v in h.js("physician", "visits", patient, env=env)["visits"]
                      if h.js("physician", "show", v["id"], env=env)["wound"]]  # fmt: skip
        assert {v1, v2} <= set(with_wound)
        points = page.locator('[data-testid="area-plot"] circle.point')
        assert points.count() == len(with_wound)
        plotted = {points.nth(i).get_attribute("data-visit") for i in range(points.count())}
        assert plotted == set(with_wound)
        # the progress plots, from the server's records: one point per measured visit, the
        # first visit's PAR 0, the later ones' the area's reduction since the first
        page.wait_for_selector(f'[data-testid="par-plot"][data-points="{len(with_wound)}"]')
        page.wait_for_selector(f'[data-testid="infection-plot"][data-points="{len(with_wound)}"]')
        par = page.locator('[data-testid="par-plot"] circle.point')
        assert float(par.nth(0).get_attribute("data-value") or "nan") == 0.0
        note = page.locator('[data-testid="progress-note"]').inner_text()
        assert note.startswith(("as of the latest visit", "a healing prediction needs")), note
        _shot(page.locator('[data-testid="progress"]'), "viewer-progress.png")
        # the radiology list loaded from the hospital (none imported for this patient)
        page.wait_for_selector('[data-testid="radiology-list"][data-count="0"]', state="attached")
        assert (
            page.locator('[data-testid="radiology-status"]').inner_text() == "no radiology images"
        )

        # play, then seek by time
        page.click('[data-testid="play"]')
        page.wait_for_selector('[data-testid="current-view"][data-index]:not([data-index="0"])')
        page.click('[data-testid="play"]')  # pause
        page.locator('[data-testid="time-slider"]').evaluate(
            "s => { s.value = '1.5'; s.dispatchEvent(new Event('input')); }"
        )
        page.wait_for_selector('[data-testid="clock"]:text-is("1.5 s")')

        # comments: add one, see it listed
        page.fill('[data-testid="comment-text"]', "Edges flatter than at the previous visit.")
        page.click('[data-testid="comment-add"]')
        page.wait_for_selector('[data-testid="comment"]:has-text("Edges flatter")')
        listed = h.js("physician", "comments", v2, env=env)["comments"]
        assert listed[-1]["body"] == "Edges flatter than at the previous visit."

        # sensors: the visit is over, so the robot is not connected to it
        page.click('[data-testid="request-sensors"]')
        page.wait_for_selector('[data-testid="sensor-status"]:has-text("not connected")')
        assert errors == []
        page.screenshot(path=str(ARTIFACTS / "viewer-page.png"), full_page=True)
    finally:
        logged = viewer.close()
    assert "Doe" not in logged and "MRN" not in logged  # no PHI in the viewer's log


def _live_tiles(page: Any) -> list[tuple[np.ndarray, np.ndarray]]:
    """Each live camera tile's picture (RGB, drawn from its video element) and a small grey
    thumbnail of it (for telling the cameras apart)."""
    got = page.evaluate("""() => [1, 2, 3, 4].map((cam) => {
        const v = document.querySelector(`[data-testid="live-camera-${cam}"] video`);
        const c = document.createElement("canvas");
        c.width = v.videoWidth; c.height = v.videoHeight;
        c.getContext("2d").drawImage(v, 0, 0);
        return c.toDataURL("image/png");
    })""")
    import base64

    out = []
    for url in got:
        data = base64.b64decode(url.split(",", 1)[1])
        bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
        grey = cv2.resize(
            cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), (32, 24), interpolation=cv2.INTER_AREA
        )
        out.append((np.asarray(bgr[:, :, ::-1]), grey.astype(np.float64)))
    return out


def _polygon_px(points: list[tuple[float, float]]) -> float:
    xs, ys = np.array([p[0] for p in points]), np.array([p[1] for p in points])
    return float(abs(np.dot(xs, np.roll(ys, 1)) - np.dot(ys, np.roll(xs, 1))) / 2)


@pytest.mark.browser
def test_viewer_redraws_roi_on_live_visit(recorded: Recorded, tmp_path: Path, browser: Any) -> None:
    h, patient = recorded.h, recorded.patient
    h.book(2)
    # capturing still when the redrawn ROI is sent and its wound measured (the browser
    # checks before it take over 45 s on a loaded host); the module's teardown stops it
    h.start_robot(2, seconds=150)
    _wait_log(h, "robot-2", "default ROI")
    env = _env(tmp_path / "doc")
    _login(h, env)
    viewer = Viewer(h, env)
    try:
        page, errors = _open_page(browser, viewer.url)
        page.locator(f'[data-testid="patient"][data-patient="{patient}"]').click()
        live = page.locator('[data-testid="visit"][data-status="in-progress"]')
        live.wait_for()
        page.wait_for_selector('main[data-visit="' + live.get_attribute("data-visit") + '"]')
        # the live pictures (WebRTC): the four cameras and the sound in one connection
        page.wait_for_selector('[data-testid="current-view"][data-live="video"]', timeout=30_000)
        for cam in (1, 2, 3, 4):
            page.wait_for_selector(f'[data-testid="live-camera-{cam}"][data-ready="1"]')
        page.wait_for_selector('[data-testid="current-view"][data-ready="1"]')
        page.wait_for_selector('[data-testid="previous-view"][data-ready="1"]')
        _not_blank(_canvas_rgb(page, "current-view"), "live view")
        tiles = _live_tiles(page)
        for cam, (rgb, _) in enumerate(tiles, 1):
            _not_blank(rgb, f"live camera {cam}")
        for a in range(4):  # four cameras, not one shown four times
            for b in range(a + 1, 4):
                diff = float(np.abs(tiles[a][1] - tiles[b][1]).mean())
                assert diff > 2.0, (a + 1, b + 1, diff)
        _not_blank(_shot(page.locator('[data-testid="live-view"]'), "viewer-live-cameras.png"),
                   "live cameras screenshot")  # fmt: skip
        _shot(page.locator(".views"), "viewer-live.png")
        mode = page.locator('[data-testid="current-view"]').get_attribute("data-live")
        # the sound: muted at first (no autoplay with sound), its packets arriving; a click on
        # Unmute plays it, and what plays is not silence (the synthetic voice)
        sound = page.locator('[data-testid="live-audio"]')
        assert page.locator("#live-audio").evaluate("a => a.muted") is True
        page.wait_for_function(
            "() => Number(document.querySelector('[data-testid=\"live-audio\"]')"
            ".dataset.packets || 0) > 0", timeout=30_000)  # fmt: skip
        page.click('[data-testid="live-mute"]')
        assert page.locator("#live-audio").evaluate("a => a.muted") is False
        page.wait_for_function(
            "() => Number(document.querySelector('[data-testid=\"live-audio\"]')"
            ".dataset.rms || 0) > 0.01", timeout=30_000)  # fmt: skip
        print(f"live sound: {sound.get_attribute('data-packets')} packets, "
              f"peak rms {sound.get_attribute('data-rms')}")  # fmt: skip

        # README step 4: click the outline on the current view, double-click to send
        editor = page.locator('[data-testid="roi-editor"]')
        editor.scroll_into_view_if_needed()  # below the live cameras
        box = editor.bounding_box()
        size = editor.evaluate("c => [c.width, c.height]")
        corners = [(0.36, 0.34), (0.66, 0.31), (0.70, 0.63), (0.40, 0.68)]
        for i, (fx, fy) in enumerate(corners):
            x, y = box["x"] + fx * box["width"], box["y"] + fy * box["height"]
            if i == len(corners) - 1:
                page.mouse.dblclick(x, y)
            else:
                page.mouse.click(x, y)
        status = page.locator('[data-testid="roi-status"]')
        page.wait_for_selector('[data-testid="roi-status"][data-state="sent"],'
                               '[data-testid="roi-status"][data-state="arrived"]')  # fmt: skip
        _wait_log(h, "robot-2", "server request: roi", limit=30)  # it reached the robot
        page.wait_for_selector('[data-testid="roi-status"][data-state="arrived"]', timeout=60_000)
        area = page.locator('[data-testid="roi-area"]')
        drawn = _polygon_px([(fx * size[0], fy * size[1]) for fx, fy in corners])
        got = float(area.get_attribute("data-px"))
        assert abs(got - drawn) / drawn < 0.1, (got, drawn, status.inner_text())
        # the robot recomputes the wound in the new ROI; the page shows it when it arrives
        page.wait_for_selector('[data-testid="roi-wound"][data-mm2]', timeout=60_000)
        mm2 = float(page.locator('[data-testid="roi-wound"]').get_attribute("data-mm2"))
        assert mm2 > 0
        shot = _shot(page.locator(".compare"), "viewer-live-roi.png")
        _not_blank(shot, "live ROI screenshot")
        # a click on another camera's tile puts that camera in the current view (the same
        # connection: all four are there already)
        page.locator('[data-testid="live-camera-2"]').click()
        page.wait_for_selector('[data-testid="current-view"][data-camera="2"]')
        assert page.locator('[data-testid="camera-select"]').input_value() == "2"
        _not_blank(_canvas_rgb(page, "current-view"), "live view of camera 2")
        assert errors == []
    finally:
        viewer.close()
    print(f"live view through: {mode}")
