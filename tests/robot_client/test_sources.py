"""Camera sources: the simulator, recorded folders (y4m, FFmpeg), refusals."""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np
import pytest
from numpy.typing import NDArray

from robot_client.sources import (
    FolderSource,
    Picture,
    SimSource,
    bgr_to_planes,
    open_source,
    planes_to_bgr,
    sim_rig,
)
from shared.errors import InputError
from shared.sim.render import Camera, render
from shared.sim.scene import COLOURS, PHOTO, Patient, _waves
from shared.vision import y4m
from tests.robot_client.conftest import LASER_EVERY, SIM_SIZE

W, H = 32, 24
F64 = NDArray[np.float64]


def _check_set(pictures: list[Picture], index: int, size: tuple[int, int]) -> None:
    w, h = size
    assert [p.camera for p in pictures] == [1, 2, 3, 4]
    assert {p.index for p in pictures} == {index}
    for p in pictures:
        assert p.planes[0].shape == (h, w) and p.planes[0].dtype == np.uint8
        assert p.planes[1].shape == p.planes[2].shape == (h // 2, w // 2)


def test_sim_sets_truth_and_laser_schedule(sim: SimSource) -> None:
    assert (sim.width, sim.height, sim.cameras) == (*SIM_SIZE, 4)
    assert [c["image_size"] for c in sim.rig["cameras"]] == [list(SIM_SIZE)] * 4
    first = sim.frame(0, captured_at=100.0)
    _check_set(first, 0, SIM_SIZE)
    assert all(p.captured_at == 100.0 for p in first)
    assert sim.truth is not None and sim.truth["index"] == 0
    assert sim.truth["wound_area_mm2"] == pytest.approx(sim.patient.wound.area_mm2)
    lasers = [sim.frame(k)[0].laser_on for k in range(2 * LASER_EVERY)]
    assert [k for k, on in enumerate(lasers) if on] == [LASER_EVERY - 1, 2 * LASER_EVERY - 1]
    # breathing moves the skin: the true distance changes over the visit
    sim.frame(10)
    d10 = sim.truth["distance_mm"]
    sim.frame(20)
    assert abs(sim.truth["distance_mm"] - d10) > 0.5
    # fresh noise on every frame, the same scene underneath
    a, b = sim.frame(1)[0].planes[0], sim.frame(1)[0].planes[0]
    assert not np.array_equal(a, b)
    assert np.abs(a.astype(int) - b.astype(int)).mean() < 3
    # the wound shows where the truth mask says: redder than the skin around it
    bgr = planes_to_bgr(sim.frame(0)[0].planes).astype(float)
    redness = bgr[..., 2] - bgr[..., 1]
    mask = sim.wound_masks[0]
    assert mask.sum() > 100
    assert redness[mask].mean() > redness[~mask].mean() + 8


@dataclass(frozen=True)
class SmoothSkin(Patient):
    """The simulated patient without pores (finer than a small test picture's pixels,
    they alias and no resampling can match a point-sampled render)."""

    def colour(self, u: F64, v: F64) -> F64:
        label = self.wound.tissue(u, v)
        base = np.asarray([COLOURS[k] for k in range(4)])[label]
        tone = 1 + 0.08 * _waves(u, v, self.seed, count=10, shortest_mm=3.0, longest_mm=60.0)
        return np.asarray(base * tone[:, None], np.float64)


def test_sim_animation_matches_ray_casting() -> None:
    """The cheap per-frame warp matches ray-casting the moved skin (breathing exaggerated)."""
    from robot_client.sources import _expose, _levels_to_yuv

    w, h = 192, 144
    patient = SmoothSkin(distance_mm=600.0, tilt_deg=(6.0, -4.0), breathing_mm=25.0)
    source = SimSource(width=w, height=h, fps=4.0, patient=patient, supersample=1)
    c = source.rig["cameras"][2]
    cam = Camera(
        np.asarray(c["camera_matrix"]), np.asarray(c["dist_coeffs"]), np.asarray(c["R"]),
        np.asarray(c["t"]), (w, h),
    )  # fmt: skip
    k = 1  # t = 0.25 s: a quarter period, the skin 25 mm nearer
    direct = render(cam, patient.surface(k / 4.0), patient.colour, supersample=1)
    want = _levels_to_yuv(_expose(direct.image.astype(np.float32), None, PHOTO))[0]
    got = source.frame(k)[2].planes[0].astype(float)
    still = source.frame(0)[2].planes[0].astype(float)
    inner = np.s_[8:-8, 8:-8]
    error = np.abs(got - want)[inner].mean()
    assert error < 2.0  # sensor noise (~0.7 mean absolute) and the wound's sharp edge
    assert np.abs(still - want)[inner].mean() > 1.5 * error


async def test_sim_paces_in_real_time_and_ends() -> None:
    source = SimSource(width=64, height=48, fps=20.0, visit_seconds=0.25, supersample=1)
    got = []
    while (pictures := await source.read()) is not None:
        got.append(pictures)
    assert [s[0].index for s in got] == [0, 1, 2, 3, 4]
    stamps = [s[0].captured_at for s in got]
    assert stamps == sorted(stamps) and stamps[-1] - stamps[0] >= 4 / 20.0 * 0.9
    assert await source.read() is None
    await source.aclose()


async def test_sim_keeps_its_frame_clock_when_the_consumer_lags() -> None:
    import asyncio

    source = SimSource(width=64, height=48, fps=20.0, visit_seconds=0.4, supersample=1)
    stamps = []
    while (pictures := await source.read()) is not None:
        stamps.append(pictures[0].captured_at)
        if len(stamps) == 2:
            await asyncio.sleep(0.2)  # four frame periods late: caught up, not dropped
    assert len(stamps) == 8
    steps = np.diff(stamps)
    assert np.allclose(steps, 1 / 20.0, atol=0.01)


async def test_sim_stop_ends_early() -> None:
    source = SimSource(width=64, height=48, visit_seconds=10.0, supersample=1, realtime=False)
    assert await source.read() is not None
    source.stop()
    assert await source.read() is None


def test_sim_rig_sizes() -> None:
    rig = sim_rig(640, 480)
    assert rig["cameras"][0]["camera_matrix"][0] == [900.0, 0.0, 320.0]
    small = sim_rig(320, 180)
    assert small["cameras"][0]["camera_matrix"][0] == [450.0, 0.0, 160.0]
    assert small["cameras"][0]["image_size"] == [320, 180]
    with pytest.raises(InputError):
        SimSource(width=33, height=24)


def test_colour_round_trip() -> None:
    from robot_client.sources import _levels_to_yuv

    rng = np.random.default_rng(1)
    blocks = rng.integers(30, 220, (H // 2, W // 2, 3), np.uint8)
    image = np.repeat(np.repeat(blocks, 2, axis=0), 2, axis=1)  # chroma constant per 2x2
    planes = bgr_to_planes(image)
    assert planes[0].shape == (H, W) and planes[1].shape == (H // 2, W // 2)
    assert np.abs(planes_to_bgr(planes).astype(int) - image.astype(int)).max() <= 3
    # the simulator's float conversion is OpenCV's (one convention at the boundary)
    floats = _levels_to_yuv(image.astype(np.float32))
    for mine, cv in zip(floats, planes, strict=True):
        assert np.abs(np.rint(mine) - cv).max() <= 1
    grey = np.full((H, W, 3), 128, np.uint8)
    y, u, v = bgr_to_planes(grey)
    assert abs(int(y[0, 0]) - (16 + round(128 * 219 / 255))) <= 1  # limited range
    assert int(u[0, 0]) == int(v[0, 0]) == 128


# ---------------------------------------------------------------------------- folders


def _rig(w: int = W, h: int = H) -> dict[str, Any]:
    return sim_rig(w, h)


def _y4m(
    path: Path, frames: list[list[np.ndarray]], flag: str = "p", w: int = W, h: int = H
) -> None:
    header = y4m.parse_header(f"YUV4MPEG2 W{w} H{h} F25:1 I{flag} A1:1 C420jpeg".encode())
    with path.open("wb") as f:
        y4m.write_header(f, header)
        for planes in frames:
            y4m.write_frame(f, header, planes)


def _frames(n: int, seed: int, w: int = W, h: int = H) -> list[list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    return [
        [rng.integers(0, 256, s, np.uint8) for s in ((h, w), (h // 2, w // 2), (h // 2, w // 2))]
        for _ in range(n)
    ]


def _folder(tmp_path: Path, frames: int = 3, flag: str = "p") -> list[list[list[np.ndarray]]]:
    (tmp_path / "RIG.json").write_text(json.dumps(_rig()))
    written = []
    for n in range(1, 5):
        f = _frames(frames, n)
        _y4m(tmp_path / f"camera-{n}.y4m", f, flag)
        written.append(f)
    return written


async def test_folder_y4m_planes_untouched(tmp_path: Path) -> None:
    written = _folder(tmp_path, frames=3)
    source = open_source(str(tmp_path), realtime=False)
    assert (source.width, source.height, source.cameras, source.fps) == (W, H, 4, 25.0)
    assert source.rig == _rig()
    for k in range(3):
        pictures = await source.read()
        assert pictures is not None
        _check_set(pictures, k, (W, H))
        for cam, p in enumerate(pictures):
            assert p.laser_on  # recorded rig videos: the spot throughout
            for got, want in zip(p.planes, written[cam][k], strict=True):
                np.testing.assert_array_equal(got, want)
    assert await source.read() is None
    await source.aclose()


async def test_folder_paces_at_file_rate(tmp_path: Path) -> None:
    _folder(tmp_path, frames=4)
    source = open_source(str(tmp_path))
    start = time.monotonic()
    while await source.read() is not None:
        pass
    assert time.monotonic() - start >= 3 / 25.0 * 0.9
    await source.aclose()


async def test_folder_interlaced_is_deinterlaced(tmp_path: Path) -> None:
    _folder(tmp_path, frames=3, flag="t")
    source = FolderSource(tmp_path, realtime=False)
    assert source.interlaced and source.fps == 50.0
    indices: list[int] = []
    while (pictures := await source.read()) is not None:
        _check_set(pictures, len(indices), (W, H))
        indices.append(pictures[0].index)
    assert indices == list(range(6))  # two progressive frames per interlaced frame
    await source.aclose()


async def test_folder_ffmpeg_lossless_file_exact(tmp_path: Path) -> None:
    """Any FFmpeg format: a lossless FFV1 file's 4:2:0 planes arrive bit-exact."""
    (tmp_path / "RIG.json").write_text(json.dumps(_rig()))
    written = []
    for n in range(1, 5):
        frames = _frames(2, 10 + n)
        written.append(frames)
        with av.open(str(tmp_path / f"camera-{n}.mkv"), "w") as out:
            stream = out.add_stream("ffv1", rate=Fraction(15, 1))
            stream.width, stream.height, stream.pix_fmt = W, H, "yuv420p"
            for planes in frames:
                frame = av.VideoFrame(W, H, "yuv420p")
                for plane, data in zip(frame.planes, planes, strict=True):
                    view = np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)  # type: ignore[call-overload]
                    view[: data.shape[0], : data.shape[1]] = data
                for packet in stream.encode(frame):
                    out.mux(packet)
            for packet in stream.encode(None):
                out.mux(packet)
    source = open_source(str(tmp_path), realtime=False)
    assert source.fps == 15.0
    for k in range(2):
        pictures = await source.read()
        assert pictures is not None
        for cam, p in enumerate(pictures):
            for got, want in zip(p.planes, written[cam][k], strict=True):
                np.testing.assert_array_equal(got, want)
    assert await source.read() is None
    await source.aclose()


def test_folder_refusals(tmp_path: Path) -> None:
    _folder(tmp_path)
    (tmp_path / "RIG.json").unlink()
    with pytest.raises(InputError, match="RIG.json"):
        open_source(str(tmp_path))
    (tmp_path / "RIG.json").write_text("{not json")
    with pytest.raises(InputError, match="RIG.json"):
        open_source(str(tmp_path))
    (tmp_path / "RIG.json").write_text(json.dumps(_rig()))
    (tmp_path / "camera-3.y4m").unlink()
    with pytest.raises(InputError, match="camera-3"):
        open_source(str(tmp_path))
    _y4m(tmp_path / "camera-3.y4m", _frames(2, 3, 34, 24), w=34, h=24)
    with pytest.raises(InputError, match="differ in size"):
        open_source(str(tmp_path))
    (tmp_path / "camera-3.y4m").unlink()
    (tmp_path / "camera-3.mp4").write_bytes(b"this is not a video at all" * 20)
    with pytest.raises(InputError):
        open_source(str(tmp_path))
    (tmp_path / "camera-3.mp4").unlink()
    _y4m(tmp_path / "camera-3.y4m", _frames(2, 3))
    (tmp_path / "RIG.json").write_text(json.dumps(_rig(64, 48)))
    with pytest.raises(InputError, match="calibrated"):
        open_source(str(tmp_path))


def test_other_specs_refused(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="unknown camera source"):
        open_source(str(tmp_path / "nowhere"))
    with pytest.raises(InputError, match="RIG.json"):
        open_source("v4l2:/dev/video0")
    rig = tmp_path / "RIG.json"
    rig.write_text(json.dumps(_rig()))
    with pytest.raises(InputError, match="cannot open camera device"):
        open_source("v4l2:" + ",".join(f"/dev/no-such-video-{n}" for n in range(4)), rig=rig)
    with pytest.raises(InputError, match="devices"):
        open_source("v4l2:/dev/video0", rig=rig)  # 1 device, 4 rig cameras
