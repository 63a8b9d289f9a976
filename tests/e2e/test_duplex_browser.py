"""The duplex from a real browser: headless Chromium with its fake camera and microphone
(``--use-fake-device-for-media-stream``, ``--use-fake-ui-for-media-stream``: no permission
prompt) on the viewer's page (``telemed physician view``), against running admin service,
file server and simulated robot. The physician opens the live visit and clicks *Talk to the
bedside*; the robot's recording of the call then decodes to pictures of Chromium's test
pattern (not blank) and to sound (Chromium's beeps: not silence).
"""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any

import av
import numpy as np
import pytest

from tests.e2e.hospital import Hospital
from tests.e2e.test_physician import CHROMIUM, Viewer, _env, _login, _open_page, _shot, _wait_log

pytestmark = pytest.mark.slow

VISIT_RE = re.compile(r"visit opened ([0-9a-f-]{36})")


@pytest.fixture
def fake_media_browser() -> Any:
    if not CHROMIUM.exists():
        pytest.skip(f"{CHROMIUM} is not installed (apt-get install chromium)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as pw:
        args = ["--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream"]  # fmt: skip
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=args)
        try:
            yield b
        finally:
            b.close()


def _wait_file(folder: Path, min_bytes: int, limit: float = 90) -> Path:
    end = time.monotonic() + limit
    while time.monotonic() < end:
        for path in folder.glob("*.mkv") if folder.exists() else ():
            if path.stat().st_size >= min_bytes:
                return path
        time.sleep(0.2)
    raise AssertionError(f"no recording of {min_bytes} bytes in {folder}")


def test_a_call_from_chromium(tmp_path: Path, fake_media_browser: Any) -> None:
    h = Hospital(tmp_path)
    try:
        h.setup(robots=1)
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=30)
        _wait_log(h, "robot-0", "visit opened")
        found = VISIT_RE.search(h.log("robot-0"))
        assert found is not None
        visit = found.group(1)
        env = _env(tmp_path / "doc")
        _login(h, env)
        viewer = Viewer(h, env)
        try:
            page, errors = _open_page(fake_media_browser, viewer.url)
            page.locator(f'[data-testid="patient"][data-patient="{h.ids["patient"]}"]').click()
            page.wait_for_selector(f'main[data-visit="{visit}"]')
            page.click('[data-testid="duplex"]')
            page.wait_for_selector('[data-testid="duplex"][data-state="talking"]',
                                   timeout=60_000)  # fmt: skip
            path = _wait_file(tmp_path / "robot-0" / "duplex", 60_000)
            _shot(page.locator('[data-testid="duplex-panel"]'), "viewer-duplex.png")
            page.click('[data-testid="duplex"]')  # hang up
            page.wait_for_selector('[data-testid="duplex"][data-state="idle"]')
            _wait_log(h, "robot-0", f"duplex call of visit {visit} ended")
            assert not errors, errors
        finally:
            viewer.close()
        h.robot_result(0)
    finally:
        h.stop()
    assert path.stat().st_mode & 0o777 == 0o600
    with av.open(str(path)) as f:
        pictures = [fr.to_ndarray(format="gray") for fr in f.decode(video=0)]
    with av.open(str(path)) as f:
        pcm = np.concatenate([fr.to_ndarray().reshape(-1) for fr in f.decode(audio=0)])
    assert len(pictures) >= 10, len(pictures)
    last = pictures[-1].astype(np.float64)
    assert last.std() > 8 and last.shape[1] <= 640 and last.shape[0] <= 360, last.shape
    assert len({float(y.mean()) for y in pictures[-10:]}) > 1  # moving, not one frame
    windows = pcm[: len(pcm) // 4800 * 4800].reshape(-1, 4800).astype(np.float64)
    loudest = float(np.sqrt((windows**2).mean(axis=1)).max())
    print(f"chromium call: {len(pictures)} pictures {pictures[-1].shape}, "
          f"{len(pcm) / 48_000:.1f} s of sound, loudest 0.1 s rms {loudest:.0f}")  # fmt: skip
    assert loudest > 300, loudest  # the fake microphone's beeps, not silence
