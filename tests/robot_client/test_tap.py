"""The acceptance tap (``TELEMED_ROBOT_TAP_DIR``): the first two exact-ROI input pictures per
camera, as handed to the encoder, written once the visit has its id, private to the robot."""

from __future__ import annotations

import asyncio
import stat
import uuid
from pathlib import Path
from typing import Any

import numpy as np

from robot_client.agenda import AdminLink
from robot_client.config import RobotSettings
from robot_client.credentials import Credentials
from robot_client.daemon import VisitRun
from robot_client.sources import Picture
from robot_client.spool import Spool
from shared.security.tls import ensure_local_tls
from shared.vision import y4m

W, H = 64, 48


class _Files:
    """A stand-in source: four 64x48 cameras at 30 frames/s (never read here)."""

    fps, width, height, cameras = 30.0, W, H, 4
    rig: dict[str, Any] = {}


def _picture(camera: int, index: int) -> Picture:
    rng = np.random.default_rng(camera * 1000 + index)
    y = rng.integers(0, 256, (H, W), dtype=np.uint8)
    u, v = (rng.integers(0, 256, (H // 2, W // 2), dtype=np.uint8) for _ in range(2))
    return Picture((y, u, v), 100.0 + index / 30, camera, index, False)


def _run_tap(tmp_path: Path, tap: Path | None) -> tuple[dict[int, list[int]], str]:
    """Twelve sets encoded (exact every 6th picture, the cameras' schedules shifted), the
    visit's id known only after the first six."""

    async def main() -> tuple[dict[int, list[int]], str]:
        key = bytes(range(32))
        ca = ensure_local_tls(tmp_path / "tls").ca_cert.read_text()
        creds = Credentials(uuid.uuid4(), "r", "s", key, ca, "https://127.0.0.1:9",
                            "https://127.0.0.1:9")  # fmt: skip
        config = RobotSettings(workdir=tmp_path, audio="off", sensors="off", exact_fps=5.0,
                               x264_preset="ultrafast", tap_dir=tap)  # fmt: skip
        admin = AdminLink(creds, creds.admin_url)
        spool = Spool(tmp_path / "spool", key)
        booking = {"id": str(uuid.uuid4()), "starts_at": "2027-03-01T09:00:00+00:00"}
        run = VisitRun(config, creds, admin, spool, _Files(), booking, creds.server_url)  # type: ignore[arg-type]
        exact: dict[int, list[int]] = {c: [] for c in range(1, 5)}
        try:
            run._make_encoders()
            roi = np.zeros((H, W), np.bool_)
            roi[10:30, 20:50] = True
            run.rois = {f"camera-{c}": roi for c in range(1, 5)}
            for index in range(12):
                if index == 6:
                    run.visit_id = str(uuid.uuid4())
                for c in range(1, 5):
                    enc = run.encoders[f"camera-{c}"]
                    before = enc.stats.exact_pictures
                    units = run._encode(_picture(c, index))
                    assert [u.index for u in units] == [index]  # the unit's index: the source's
                    if enc.stats.exact_pictures > before:
                        exact[c].append(index)
                run._tap_write()
            if run.tap_writer is not None:
                run.tap_writer.shutdown(wait=True)
        finally:
            await run.http.aclose()
            await admin.aclose()
            for pool in (run.pool, run.analysis, run.measurer, run.spool_writer):
                pool.shutdown(wait=True)
            spool.close()
        return exact, str(run.visit_id)

    return asyncio.run(main())


def test_tap_writes_the_first_two_exact_pictures_per_camera(tmp_path: Path) -> None:
    tap = tmp_path / "robot" / "tap"
    exact, visit = _run_tap(tmp_path, tap)
    assert exact == {1: [0, 6], 2: [0, 1, 7], 3: [0, 3, 9], 4: [0, 4, 10]}
    assert sorted(p.name for p in (tap / visit).iterdir()) == [f"camera-{c}" for c in range(1, 5)]
    for camera, indices in exact.items():
        folder = tap / visit / f"camera-{camera}"
        files = sorted(folder.iterdir(), key=lambda p: int(p.stem))
        assert [p.name for p in files] == [f"{k}.y4m" for k in indices[:2]]
        for path in files:
            assert stat.S_IMODE(path.stat().st_mode) == 0o600
            with path.open("rb") as fh:
                header, frames = y4m.read(fh)
                (planes,) = list(frames)
            assert (header.width, header.height) == (W, H)
            for got, want in zip(planes, _picture(camera, int(path.stem)).planes, strict=True):
                assert np.array_equal(got, want)  # the encoder's input, exactly
    for d in (tap, tap / visit, tap / visit / "camera-1"):
        assert stat.S_IMODE(d.stat().st_mode) == 0o700


def test_no_tap_by_default(tmp_path: Path) -> None:
    assert RobotSettings(workdir=tmp_path).tap_dir is None
    exact, _ = _run_tap(tmp_path, None)
    assert exact[1] == [0, 6]
    assert not any(p.suffix == ".y4m" for p in tmp_path.rglob("*"))
