"""``telemed physician download`` and ``open`` end to end: real services on loopback (admin
service, file server, a simulated robot's visit), the real command line, the offline viewer
served by a child process after the hospital has stopped, and (where Debian's Chromium is
installed) the page in a headless browser, marked offline.

- download + open offline: the frames the offline viewer serves equal ``telemed physician
  frame`` of the same index from the server; the measurements and comments are there;
- a wrong passphrase is refused with one line; a flipped byte is refused naming the file;
- a physician outside the care team cannot download (and nothing is left behind).
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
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
PASSPHRASE = "e2e download passphrase"
COMMENT = "Edges flatter; keep the dressing."


@dataclass
class Downloaded:
    h: Hospital
    visit: str
    folder: Path
    env: dict[str, str]  # the physician's, signed in
    index: int  # a camera-1 frame that is not a key frame
    exported: Path  # `telemed physician frame` of it, from the server (PNG)
    manifest: dict[str, Any]  # the server's


def _env(home: Path, password: str = DOCTOR_PW, passphrase: str = PASSPHRASE) -> dict[str, str]:
    return {
        "TELEMED_PASSWORD": password,
        "TELEMED_PHYSICIAN_HOME": str(home),
        "PYTHON_KEYRING_BACKEND": "keyring.backends.fail.Keyring",  # no keyring: a passphrase
        "TELEMED_DOWNLOAD_PASSPHRASE": passphrase,
    }


def _login(h: Hospital, env: dict[str, str], user: str = "dr.e2e") -> None:
    h.js("physician", "login", "--url", h.server_url, "--user", user, "--ca-file", str(h.ca),
         "--hospital", "north", env=env)  # fmt: skip


def _error(h: Hospital, env: dict[str, str], *args: str) -> tuple[int, str]:
    r = h.cli("physician", *args, env=env, ok=False)
    lines = r.stderr.strip().splitlines()
    assert r.returncode != 0 and r.stdout == "", (r.returncode, r.stdout)
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    return r.returncode, lines[0]


@pytest.fixture(scope="module")
def hospital(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Hospital, str]]:
    h = Hospital(tmp_path_factory.mktemp("download"))
    try:
        h.setup(robots=1)
        h.js("admin", "user", "add", "dr.other", "--role", "physician", "--name", "Dr Other",
             "--workdir", str(h.workdir), env={"TELEMED_NEW_PASSWORD": OTHER_PW})  # fmt: skip
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=3)
        yield h, h.robot_result(0)["visit"]
    finally:
        h.stop()


def _serving(h: Hospital) -> None:
    """The hospital's services (again, if a test before stopped them)."""
    if "admin" not in h.procs:
        h.start_admin()
    if "server" not in h.procs:
        h.start_server()


def test_outside_the_care_team_cannot_download(
    hospital: tuple[Hospital, str], tmp_path: Path
) -> None:
    h, visit = hospital
    _serving(h)
    env = _env(tmp_path / "other", OTHER_PW)
    _login(h, env, user="dr.other")
    target = tmp_path / "copy"
    code, line = _error(h, env, "download", visit, str(target))
    assert code == 1 and "HTTP 404" in line and "Doe" not in line, line
    assert not target.exists()


@pytest.fixture(scope="module")
def downloaded(
    hospital: tuple[Hospital, str], tmp_path_factory: pytest.TempPathFactory
) -> Downloaded:
    h, visit = hospital
    _serving(h)
    root = tmp_path_factory.mktemp("doctor")
    env = _env(root / "home")
    _login(h, env)
    h.js("physician", "comment", visit, COMMENT, env=env)
    folder = root / "visit-copy"
    got = h.js("physician", "download", visit, str(folder), env=env)
    manifest = h.js("server", "manifest", visit, "--workdir", str(h.workdir))
    assert got["visit"] == visit and got["key"] == "passphrase"
    assert got["units"] == {s["stream"]: len(s["frames"]) for s in manifest["streams"]}
    frames = next(s["frames"] for s in manifest["streams"] if s["stream"] == "camera-1")
    index = next(f["index"] for f in frames[len(frames) // 2 :] if not f["key"])
    exported = root / "frame.png"
    h.js("physician", "frame", visit, "--camera", "1", "--index", str(index), str(exported),
         env=env)  # fmt: skip
    h.stop()  # from here on there is no hospital: the copy is opened offline
    return Downloaded(h, visit, folder, env, index, exported, manifest)


def test_the_download_is_sealed(downloaded: Downloaded) -> None:
    d = downloaded
    files = [p for p in d.folder.rglob("*") if p.is_file()]
    assert (d.folder / "download.json") in files and len(files) > 3
    for path in files:
        data = path.read_bytes()
        for plain in (b"Doe", b"MRN-E2E-1", COMMENT.encode(), b"distance_mm", b"captured_at"):
            assert plain not in data, (path, plain)
    checked = d.h.js("physician", "open", str(d.folder), "--check", env=d.env)
    assert checked["verified"] and checked["visit"] == d.visit
    assert checked["units"] == {s["stream"]: len(s["frames"]) for s in d.manifest["streams"]}


def test_wrong_passphrase_and_a_flipped_byte(downloaded: Downloaded, tmp_path: Path) -> None:
    d = downloaded
    wrong = {**d.env, "TELEMED_DOWNLOAD_PASSPHRASE": "not the passphrase"}
    code, line = _error(d.h, wrong, "open", str(d.folder), "--no-browser")
    assert code == 1 and "wrong passphrase" in line, line
    copy = tmp_path / "copy"
    shutil.copytree(d.folder, copy)
    target = copy / "media" / "camera-1" / "000000.tdl"
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0x40
    target.write_bytes(bytes(data))
    code, line = _error(d.h, d.env, "open", str(copy), "--no-browser")
    assert code == 3 and "media/camera-1/000000.tdl" in line and "altered" in line, line


def _pump(out: Any, lines: queue.Queue[str]) -> None:
    try:
        for line in out:
            lines.put(line)
    except (OSError, ValueError):
        pass  # closed


class OfflineViewer:
    """``telemed physician open DIR --no-browser`` as a child process."""

    def __init__(self, h: Hospital, folder: Path, env: dict[str, str]) -> None:
        self.proc = subprocess.Popen(  # noqa: S603
            [sys.executable, "-m", "shared.cli_entry", "physician", "open", str(folder),
             "--no-browser"],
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


def _png(data: bytes) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    assert image is not None
    return np.asarray(image)


def test_open_offline_shows_the_frames(downloaded: Downloaded, tmp_path: Path) -> None:
    d = downloaded
    env = {**d.env, "TELEMED_PHYSICIAN_HOME": str(tmp_path / "nobody")}  # no sign-in at all
    viewer = OfflineViewer(d.h, d.folder, env)
    try:
        base = viewer.url.split("/?", 1)[0]
        with httpx.Client(base_url=base, timeout=60) as http:
            assert http.get(viewer.url).status_code == 303  # the one-time link: a cookie
            session = http.get("/api/session").json()
            assert session["offline"]["visit"] == d.visit
            view = http.get(f"/api/visits/{d.visit}").json()
            assert view["distance"] and view["previous_visit"] is None
            comments = http.get(f"/api/visits/{d.visit}/comments").json()["comments"]
            assert comments[-1]["body"] == COMMENT
            frame = http.get(f"/api/visits/{d.visit}/frames/1/{d.index}")
            assert frame.status_code == 200, frame.text
            offline = _png(frame.content)
            online = _png(d.exported.read_bytes())
            assert offline.shape == online.shape and np.array_equal(offline, online)
            assert float(offline.std()) > 8.0
            r = http.post(f"/api/visits/{d.visit}/comments", json={"body": "x"},
                          headers={"Origin": base})  # fmt: skip
            assert r.status_code == 409 and r.json()["type"] == "urn:telemed:problem:offline"
    finally:
        logged = viewer.close()
    assert "verified" in logged and "Doe" not in logged


@pytest.mark.browser
def test_offline_page_in_a_browser(downloaded: Downloaded, tmp_path: Path) -> None:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    d = downloaded
    env = {**d.env, "TELEMED_PHYSICIAN_HOME": str(tmp_path / "nobody")}
    viewer = OfflineViewer(d.h, d.folder, env)
    try:
        with sync_api.sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=str(CHROMIUM),
                                         args=["--no-sandbox", "--disable-gpu",
                                               "--disable-dev-shm-usage"])  # fmt: skip
            try:
                page = browser.new_page(viewport={"width": 1400, "height": 1000})
                errors: list[str] = []
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.set_default_timeout(60_000)
                page.goto(viewer.url)
                page.wait_for_selector('[data-testid="offline"]:not([hidden])')
                page.locator('[data-testid="patient"]').first.click()
                page.wait_for_selector(f'main[data-visit="{d.visit}"]')
                page.wait_for_selector('[data-testid="current-view"][data-ready="1"]')
                url = page.evaluate(
                    "document.querySelector('[data-testid=\"current-view\"]').toDataURL()"
                )
                import base64

                shown = _png(base64.b64decode(url.split(",", 1)[1]))
                assert float(shown.std()) > 8.0 and float(shown.mean()) > 20.0
                assert page.locator('[data-testid="comment"]').last.inner_text().endswith(COMMENT)
                assert page.locator('[data-testid="request-sensors"]').is_disabled()
                ARTIFACTS.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(ARTIFACTS / "viewer-offline.png"), full_page=True)
                assert errors == []
            finally:
                browser.close()
    finally:
        viewer.close()
    print(json.dumps({"offline_page": "ok"}))
