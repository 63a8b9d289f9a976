"""A visit recorded through the ingest path (a simulated robot, real services on loopback,
TLS), then issue 15's physician reads of it: ``telemed physician export`` writes an H.264
MP4 holding every stored camera frame close to the server's decoded frames; the frame at a
time is the frame of that index exactly; the segments' byte ranges piece together the
stored units; the FHIR Bundle validates; the pair view has no previous visit."""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest

from tests.e2e.hospital import DOCTOR_PW, Hospital
from tests.e2e.test_physician_download import _env, _login
from tests.file_server.test_export_api import _frames, _psnr
from tests.file_server.test_fhir_api import _validate
from tests.file_server.test_records_api import _y4m

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def hospital(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[Hospital, str]]:
    h = Hospital(tmp_path_factory.mktemp("export"))
    try:
        h.setup(robots=1)
        h.start_admin()
        h.start_server()
        h.book(0)
        h.start_robot(0, seconds=3)
        yield h, h.robot_result(0)["visit"]
    finally:
        h.stop()


def _http(h: Hospital) -> httpx.Client:
    token = httpx.post(f"{h.admin_url}/auth/token", verify=h.tls(),
                       data={"grant_type": "password", "username": "dr.e2e",
                             "password": DOCTOR_PW}).json()["access_token"]  # fmt: skip
    return httpx.Client(base_url=h.server_url, verify=h.tls(), timeout=60,
                        headers={"Authorization": f"Bearer {token}"})  # fmt: skip


def _camera(manifest: dict[str, Any], stream: str = "camera-1") -> list[dict[str, Any]]:
    frames: list[dict[str, Any]] = next(
        s["frames"] for s in manifest["streams"] if s["stream"] == stream
    )
    return frames


def test_export_holds_every_frame(hospital: tuple[Hospital, str], tmp_path: Path) -> None:
    h, visit = hospital
    env = _env(tmp_path / "home")
    _login(h, env)
    out = tmp_path / "visit.mp4"
    got = h.js("physician", "export", visit, "--camera", "1", str(out), env=env)
    assert got["out"] == str(out) and got["bytes"] == out.stat().st_size > 0
    manifest = h.js("server", "manifest", visit, "--workdir", str(h.workdir))
    frames = _camera(manifest)
    (codec, profile, w, h_px, _), pictures = _frames(out.read_bytes())
    assert codec == "h264" and profile == "High"
    assert len(pictures) == len(frames)  # every stored frame (the first unit is a key unit)
    with _http(h) as http:
        for k in (0, len(frames) // 2, len(frames) - 1):
            index = frames[k]["index"]
            r = http.get(f"/visits/{visit}/streams/camera-1/frames/{index}",
                         params={"format": "y4m"})  # fmt: skip
            assert r.status_code == 200, r.text
            _, planes = _y4m(r.content)
            assert planes[0].shape == (h_px, w)
            assert _psnr(pictures[k][1][0], planes[0]) > 35, k


def test_frame_at_ranges_fhir_compare(hospital: tuple[Hospital, str]) -> None:
    h, visit = hospital
    manifest = h.js("server", "manifest", visit, "--workdir", str(h.workdir))
    frames = _camera(manifest)
    with _http(h) as http:
        target = frames[len(frames) // 3]
        at = http.get(f"/visits/{visit}/streams/camera-1/frames",
                      params={"at": target["captured_at"], "format": "y4m"})  # fmt: skip
        assert at.status_code == 200 and at.headers["x-frame-index"] == str(target["index"])
        same = http.get(f"/visits/{visit}/streams/camera-1/frames/{target['index']}",
                        params={"format": "y4m"})  # fmt: skip
        assert at.content == same.content

        segments = http.get(f"/visits/{visit}/streams/camera-1/segments").json()["segments"]
        assert sum(s["units"] for s in segments) == len(frames)
        seg = segments[0]
        url = f"/visits/{visit}/streams/camera-1/segments/{seg['sequence']}"
        n = seg["size_bytes"]
        head = http.get(url, headers={"Range": f"bytes=0-{n // 3}"})
        tail = http.get(
            url, headers={"Range": f"bytes={n // 3 + 1}-", "If-Range": head.headers["etag"]}
        )
        assert head.status_code == tail.status_code == 206
        whole = head.content + tail.content
        assert hashlib.sha256(whole).hexdigest() == seg["sha256"]
        units = b"".join(
            http.get(f"/visits/{visit}/streams/camera-1/units/{f['index']}").content
            for f in frames
            if seg["first_index"] <= f["index"] <= seg["last_index"]
        )
        assert whole == units  # the plaintext is the stored units back to back
        assert http.get(url, headers={"Range": f"bytes={n}-"}).status_code == 416

        bundle = http.get(f"/visits/{visit}/fhir")
        assert (
            bundle.status_code == 200 and bundle.headers["content-type"] == "application/fhir+json"
        )
        _validate(bundle.json())
        media = [
            e["resource"]
            for e in bundle.json()["entry"]
            if e["resource"]["resourceType"] == "Media"
        ]
        assert {m["deviceName"] for m in media} == {"camera-1", "camera-2", "camera-3", "camera-4"}

        pair = http.get(f"/visits/{visit}/compare").json()
        assert pair["current"]["visit"] == visit and pair["previous"] is None
        assert [c["stream"] for c in pair["cameras"]] == ["camera-1", "camera-2", "camera-3",
                                                          "camera-4"]  # fmt: skip
        assert all(np.isfinite(pair["current"]["distance_summary"]["distance_mm"]) for _ in [0])


FUZZ_EXAMPLES = int(os.environ.get("TELEMED_FUZZ_EXAMPLES", "12"))
NEW_ROUTES = (
    r"/visits/\{visit_id\}/(compare|fhir|streams/\{stream\}/(segments.*|export\.mp4|frames))$"
)


def test_schema_fuzzing_of_the_new_routes(hospital: tuple[Hospital, str], tmp_path: Path) -> None:
    """schemathesis against the served schema, signed in as the visit's physician: the pair
    view, FHIR, segments and their ranges, the export and the frame at a time answer no 5xx
    and only what their schema says, to generated and malformed requests alike."""
    h, _ = hospital
    st = shutil.which("st", path=str(Path(sys.executable).parent)) or shutil.which("st")
    assert st, "schemathesis (the [dev] extra) is required"
    with _http(h) as http:
        token = http.headers["Authorization"]
    proc = subprocess.run(  # noqa: S603
        [st, "run", h.server_url + "/openapi.json", "-H", f"Authorization: {token}",
         "--tls-verify", str(h.ca), "--include-path-regex", NEW_ROUTES,
         "--checks", "all", "--exclude-checks", "positive_data_acceptance",
         "--max-examples", str(FUZZ_EXAMPLES), "--workers", "1", "--seed", "20261217",
         "--no-color", "--generation-database", "none"],
        capture_output=True, text=True, timeout=600, check=False, cwd=tmp_path,
    )  # fmt: skip
    summary = proc.stdout[-3000:]
    print(f"schemathesis (the new file server routes): {summary}")  # shown with pytest -s
    assert proc.returncode == 0, summary
    assert " passed" in summary and "failures" not in summary.split("Test cases:")[-1]
    selected = re.search(r"Selected: (\d+)/", summary)
    assert selected is not None and int(selected.group(1)) == 6, summary  # every new route
