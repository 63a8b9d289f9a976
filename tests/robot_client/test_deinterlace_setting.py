"""Interlaced files are de-interlaced by the vision default or the configured method."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from robot_client.config import RobotSettings
from robot_client.sources import open_source, sim_rig
from shared.errors import InputError
from shared.vision import y4m
from shared.vision.deinterlace import DEFAULT_METHOD, bob

W, H = 64, 48


def _folder(tmp_path: Path) -> list[list[np.ndarray]]:
    """Four cameras of two interlaced (top field first) random frames; camera 1's frames."""
    (tmp_path / "RIG.json").write_text(json.dumps(sim_rig(W, H)))
    header = y4m.parse_header(f"YUV4MPEG2 W{W} H{H} F25:1 It A1:1 C420jpeg".encode())
    first: list[list[np.ndarray]] = []
    for n in range(1, 5):
        rng = np.random.default_rng(n)
        frames = [
            [
                rng.integers(0, 256, s, np.uint8)
                for s in ((H, W), (H // 2, W // 2), (H // 2, W // 2))
            ]
            for _ in range(2)
        ]
        with (tmp_path / f"camera-{n}.y4m").open("wb") as f:
            y4m.write_header(f, header)
            for planes in frames:
                y4m.write_frame(f, header, planes)
        if n == 1:
            first = frames
    return first


async def _camera_1(tmp_path: Path, **kw: str) -> list[tuple[np.ndarray, ...]]:
    source = open_source(str(tmp_path), realtime=False, **kw)
    got = []
    while (pictures := await source.read()) is not None:
        got.append(pictures[0].planes)
    await source.aclose()
    return got


async def test_configured_method_is_used(tmp_path: Path) -> None:
    frames = _folder(tmp_path)
    linear = await _camera_1(tmp_path, deinterlace="linear")
    default = await _camera_1(tmp_path)
    assert len(linear) == len(default) == 4  # two progressive frames per interlaced frame
    for k, planes in enumerate(linear):
        for plane, source_plane in zip(planes, frames[k // 2], strict=True):
            np.testing.assert_array_equal(plane, bob(source_plane, "linear")[k % 2])
    assert any(not np.array_equal(a[0], b[0]) for a, b in zip(linear, default, strict=True))


def test_setting_default_and_refusals(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    assert RobotSettings(workdir=tmp_path).deinterlace == DEFAULT_METHOD == "motion-adaptive"
    monkeypatch.setenv("TELEMED_ROBOT_DEINTERLACE", "lanczos4")
    assert RobotSettings(workdir=tmp_path).deinterlace == "lanczos4"
    _folder(tmp_path)
    with pytest.raises(InputError, match="unknown method"):
        open_source(str(tmp_path), realtime=False, deinterlace="median")
