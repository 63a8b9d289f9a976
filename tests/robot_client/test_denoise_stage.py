"""The optional denoise stage (TELEMED_ROBOT_DENOISE): off by default, on it filters every
set the source hands the daemon before the encoders see it."""

from __future__ import annotations

import asyncio
import uuid
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pydantic import ValidationError

from robot_client.agenda import AdminLink
from robot_client.config import RobotSettings
from robot_client.credentials import Credentials
from robot_client.daemon import VisitRun
from robot_client.sources import Picture, PictureDenoiser, denoise_stage
from robot_client.spool import Spool
from shared.errors import InputError
from shared.security.tls import ensure_local_tls

W, H, SETS = 64, 48, 16
SIGMA = 5.0


def _clean() -> np.ndarray:
    y, x = np.mgrid[0:H, 0:W].astype(np.float64)
    return 110 + 40 * np.sin(x / 7.0) * np.cos(y / 5.0)


class _Noisy:
    """Four still cameras with Gaussian sensor noise (laser off), ``SETS`` sets, unpaced."""

    fps, width, height, cameras = 30.0, W, H, 4
    rig: dict[str, Any] = {}

    def __init__(self) -> None:
        self.rng = np.random.default_rng(7)
        self.index = 0
        self.handed: list[list[Picture]] = []

    async def read(self) -> list[Picture] | None:
        if self.index >= SETS:
            return None
        out = []
        for cam in range(1, 5):
            noisy = _clean() + self.rng.normal(0, SIGMA, (H, W))
            y = np.asarray(np.clip(np.rint(noisy), 0, 255), np.uint8)
            c = np.full((H // 2, W // 2), 128, np.uint8)
            out.append(Picture((y, c, c.copy()), 0.0, cam, self.index, False))
        self.index += 1
        self.handed.append(out)
        return out

    async def aclose(self) -> None:
        return None


async def _capture(tmp_path: Path, **settings: Any) -> tuple[_Noisy, list[Picture]]:
    key = bytes(range(32))
    ca = ensure_local_tls(tmp_path / "tls").ca_cert.read_text()
    creds = Credentials(
        uuid.uuid4(), "r", "s", key, ca, "https://127.0.0.1:9", "https://127.0.0.1:9"
    )
    config = RobotSettings(workdir=tmp_path, audio="off", sensors="off", **settings)
    admin = AdminLink(creds, creds.admin_url)
    spool = Spool(tmp_path / "spool", key)
    source = _Noisy()
    booking = {"id": str(uuid.uuid4()), "starts_at": "2027-03-01T09:00:00+00:00"}
    run = VisitRun(config, creds, admin, spool, source, booking, creds.server_url)  # type: ignore[arg-type]
    encoded: list[Picture] = []

    def encode(picture: Picture) -> list[Any]:
        encoded.append(picture)
        return []

    run._encode = encode  # type: ignore[method-assign]
    run.roi_method = "given"  # no default ROI search on the first set
    try:
        await run._capture_video(asyncio.get_running_loop())
    finally:
        await run.http.aclose()
        await admin.aclose()
        for pool in (run.pool, run.analysis, run.measurer, run.spool_writer):
            pool.shutdown(wait=True)
        spool.close()
    return source, encoded


def _noise_std(pictures: list[Picture]) -> float:
    return float(np.std(np.stack([p.planes[0] for p in pictures]).astype(np.float64) - _clean()))


def test_off_by_default_the_encoders_get_the_source_pictures(tmp_path: Path) -> None:
    assert RobotSettings(workdir=tmp_path).denoise == "off"
    source, encoded = asyncio.run(_capture(tmp_path))
    handed = [p for s in source.handed for p in s]
    assert len(encoded) == len(handed) == 4 * SETS
    assert {id(p) for p in encoded} == {id(p) for p in handed}  # the same objects


def test_temporal_setting_denoises_what_the_encoders_get(tmp_path: Path) -> None:
    source, encoded = asyncio.run(_capture(tmp_path, denoise="temporal"))
    assert len(encoded) == 4 * SETS
    late = [p for p in encoded if p.index >= SETS // 2]
    raw = [p for s in source.handed[SETS // 2 :] for p in s]
    ratio = _noise_std(late) / _noise_std(raw)
    assert ratio < 0.8, ratio  # the stage ran in the daemon's path (measured: 0.58)
    assert {(p.camera, p.index) for p in encoded} == {(c, i) for c in range(1, 5)
                                                       for i in range(SETS)}  # fmt: skip


def test_setting_values(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TELEMED_ROBOT_DENOISE", "temporal")
    assert RobotSettings(workdir=tmp_path).denoise == "temporal"
    monkeypatch.setenv("TELEMED_ROBOT_DENOISE", "median")
    with pytest.raises(ValidationError):
        RobotSettings(workdir=tmp_path)
    assert denoise_stage("off") is None
    assert isinstance(denoise_stage("temporal"), PictureDenoiser)
    with pytest.raises(InputError):
        denoise_stage("median")


def test_stage_keys_exposures_apart_and_resets_on_restart() -> None:
    rng = np.random.default_rng(8)
    stage = PictureDenoiser()

    def picture(index: int, laser: bool, level: float) -> Picture:
        y = np.asarray(np.clip(np.rint(level + rng.normal(0, SIGMA, (H, W))), 0, 255), np.uint8)
        c = np.full((H // 2, W // 2), 128, np.uint8)
        return Picture((y, c, c.copy()), 0.0, 1, index, laser)

    for i in range(6):  # photographs at level 150, a dim measurement frame between them
        stage(picture(i, i == 3, 40.0 if i == 3 else 150.0))
    photo = stage._filters[(1, False)]
    assert photo.pictures == 5 and photo.cuts == 0  # the dim frame is not a cut of the photos
    assert stage._filters[(1, True)].pictures == 1
    stage(picture(0, False, 150.0))  # the source restarted
    assert photo.pictures == 1
