"""A physician redraws the ROI during a live visit: the polygon goes through the file server
to the robot, which codes the new ROI exactly from the next key unit on and recomputes the
wound measurement for it; the server holds both wound reports."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import cv2
import httpx
import numpy as np
import pytest

from robot_client.pipeline import roi_from_polygon
from tests.e2e.hospital import DOCTOR_PW, Hospital

pytestmark = pytest.mark.slow


def _wait(what: str, probe: Any, limit: float = 60.0) -> Any:
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        value = probe()
        if value:
            return value
        time.sleep(0.5)
    raise AssertionError(f"timed out waiting for {what}")


def _mask(resp: httpx.Response) -> np.ndarray:
    assert resp.status_code == 200, resp.text
    image = cv2.imdecode(np.frombuffer(resp.content, np.uint8), cv2.IMREAD_GRAYSCALE)
    return np.asarray(image > 127)


@pytest.mark.parametrize("backend", ["sqlite"])
def test_a_physicians_roi_redraw_is_coded_exactly_and_remeasured(
    tmp_path: Path, db_url: str
) -> None:
    h = Hospital(tmp_path, database_url=db_url)
    try:
        h.setup(robots=1)
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=14)
        tls = h.tls()
        token = httpx.post(h.admin_url + "/auth/token", verify=tls, data={
            "grant_type": "password", "username": "dr.e2e", "password": DOCTOR_PW,
        }).json()["access_token"]  # fmt: skip
        doctor = {"Authorization": f"Bearer {token}"}
        server = httpx.Client(base_url=h.server_url, verify=tls, headers=doctor, timeout=30)

        def visit_id() -> str | None:
            items = httpx.get(h.admin_url + "/visits", verify=tls, headers=doctor).json()
            return str(items["items"][0]["id"]) if items.get("items") else None

        visit = _wait("the visit to open", visit_id)
        view = _wait(
            "the default wound report",
            lambda: (v := server.get(f"/visits/{visit}").json()).get("wound") and v,
        )
        first = view["wound"][0]
        assert first["area_mm2"] > 100  # the simulated wound, a few cm^2
        # the default ROI (frame 0 is a key unit with the exact ROI): a square at its centre
        url = f"/visits/{visit}/streams/camera-1/frames/0/roi.png"
        old = _mask(_wait("frame 0", lambda: (r := server.get(url)).status_code == 200 and r))
        ys, xs = np.nonzero(old)
        cx, cy = float(xs.mean()), float(ys.mean())
        polygon = [[cx - 12, cy - 12], [cx + 12, cy - 12], [cx + 12, cy + 12], [cx - 12, cy + 12]]
        r = server.post(f"/visits/{visit}/requests",
                        json={"what": "roi", "stream": "camera-1", "polygon": polygon})  # fmt: skip
        assert r.status_code == 202, r.text
        result = h.robot_result(0)
        assert result["complete"], result
        view = server.get(f"/visits/{visit}").json()
        assert len(view["wound"]) == 2, view["wound"]
        second = max(view["wound"], key=lambda w: w["measured_at"])
        assert second["area_mm2"] < 0.8 * first["area_mm2"]  # the square, not the wound
        # what is coded exactly changed: the last picture carrying the exact ROI (one a
        # second, and the forced key unit after the redraw) carries the new ROI
        manifest = server.get(f"/visits/{visit}/manifest").json()
        cam = next(s for s in manifest["streams"] if s["stream"] == "camera-1")["frames"]
        new = np.zeros_like(old)
        for f in cam[::-1][:20]:
            new = _mask(server.get(f"/visits/{visit}/streams/camera-1/frames/{f['index']}/roi.png"))
            if new.any():
                break
        drawn = roi_from_polygon(polygon, old.shape[1], old.shape[0])
        assert new[drawn].mean() > 0.99  # the new ROI is exact
        old_only = old & ~drawn
        assert old_only.sum() > 1000 and new[old_only].mean() < 0.2  # the old one no longer
        server.close()
    finally:
        h.stop()
