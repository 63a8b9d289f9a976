"""The synthetic load source: sizes that average the bit rate, keys in place, determinism."""

from __future__ import annotations

import asyncio

import pytest

from robot_client.pipeline import EncodedUnit
from robot_client.sources import open_source
from robot_client.synthetic import SyntheticEncoder, SyntheticSource, parse_spec
from shared.errors import InputError


def _units(source: SyntheticSource, requests: tuple[int, ...] = ()) -> list[list[EncodedUnit]]:
    """Every set of ``source`` through its encoders (camera i's units at position i)."""
    encoders = [source.make_encoder(c) for c in range(1, source.cameras + 1)]
    out: list[list[EncodedUnit]] = [[] for _ in encoders]

    async def go() -> None:
        while (pictures := await source.read()) is not None:
            for enc, pic, units in zip(encoders, pictures, out, strict=True):
                if pic.index in requests:
                    enc.request_key()
                units.extend(enc.encode(pic, None))
            assert len(pictures) == source.cameras
            assert not any(p.laser_on for p in pictures)

    asyncio.run(go())
    return out


def test_spec_and_source_shape() -> None:
    source = open_source("synthetic:4e6:30", visit_seconds=2.0, realtime=False)
    assert isinstance(source, SyntheticSource)
    assert (source.fps, source.cameras, source.width, source.height) == (30.0, 4, 64, 48)
    assert source.frames == 60
    assert open_source("synthetic:1e6", visit_seconds=1.0).fps == 30.0
    assert parse_spec("synthetic:2.5e5:15") == (2.5e5, 15.0)
    for bad in ("synthetic:", "synthetic:x", "synthetic:-1", "synthetic:1e6:0", "synthetic:1:2:3"):
        with pytest.raises(InputError):
            open_source(bad)


@pytest.mark.parametrize(("bitrate", "fps"), [(4e6, 30.0), (5e5, 15.0)])
def test_sizes_average_the_bitrate_and_keys_every_fps_pictures(bitrate: float, fps: float) -> None:
    seconds = 4.0
    source = SyntheticSource(bitrate, fps, visit_seconds=seconds, realtime=False)
    per_camera = _units(source)
    gop = round(fps)
    for camera, units in enumerate(per_camera, start=1):
        assert [u.index for u in units] == list(range(round(seconds * fps)))
        assert {u.stream for u in units} == {f"camera-{camera}"}
        assert [u.index for u in units if u.key] == list(range(0, len(units), gop))
        mean_bits = 8 * sum(len(u.data) for u in units) / seconds
        assert abs(mean_bits - bitrate) <= 0.1 * bitrate
        key, other = len(units[0].data), len(units[1].data)
        assert abs(key / other - 3.0) < 0.01


def test_key_on_request() -> None:
    source = SyntheticSource(4e6, 30.0, visit_seconds=2.0, realtime=False)
    units = _units(source, requests=(7, 45))[0]
    assert [u.index for u in units if u.key] == [0, 7, 30, 45]


def test_deterministic_and_every_unit_differs() -> None:
    def run() -> list[list[EncodedUnit]]:
        return _units(SyntheticSource(4e6, 30.0, visit_seconds=1.0, realtime=False))

    first, second = run(), run()
    assert [[u.data for u in cam] for cam in first] == [[u.data for u in cam] for cam in second]
    everything = [u.data for cam in first for u in cam]
    assert len(set(everything)) == len(everything)
    other_seed = _units(SyntheticSource(4e6, 30.0, visit_seconds=1.0, realtime=False, seed=1))
    assert other_seed[0][1].data != first[0][1].data
    assert first[0][3].data[:8] == (3).to_bytes(8, "big")


def test_encoder_refuses_another_cameras_picture() -> None:
    source = SyntheticSource(1e6, 10.0, visit_seconds=1.0, realtime=False)
    enc: SyntheticEncoder = source.make_encoder(2)
    assert enc.codec == "synthetic" and enc.flush() == []
    pictures = asyncio.run(source.read())
    assert pictures is not None
    with pytest.raises(InputError):
        enc.encode(pictures[0], None)


def test_gate_holds_the_first_set() -> None:
    source = SyntheticSource(1e6, 10.0, visit_seconds=1.0, realtime=False)
    gate = asyncio.Event()
    source.gate = gate

    async def go() -> bool:
        reader = asyncio.create_task(source.read())
        await asyncio.sleep(0.05)
        waiting = not reader.done()
        gate.set()
        assert await reader is not None
        return waiting

    assert asyncio.run(go())
