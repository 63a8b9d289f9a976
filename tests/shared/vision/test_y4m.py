"""y4m I/O and ``telemed vision deinterlace``: contract, colour formats, malformed input."""

from __future__ import annotations

import io
import json
import subprocess
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.vision import y4m
from shared.vision.deinterlace import interpolate_field
from tests.conftest import run_telemed


def make_stream(
    w: int, h: int, frames: int, colour: str = "420jpeg", flag: str = "t", seed: int = 0
) -> tuple[bytes, list[list[np.ndarray]]]:
    header = y4m.parse_header(f"YUV4MPEG2 W{w} H{h} F30000:1001 I{flag} A1:1 C{colour}".encode())
    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    y4m.write_header(buf, header)
    written = []
    for _ in range(frames):
        planes = [rng.integers(0, 256, shape, np.uint8) for shape in header.planes]
        y4m.write_frame(buf, header, planes)
        written.append(planes)
    return buf.getvalue(), written


@pytest.mark.parametrize("colour", ["420jpeg", "420mpeg2", "420paldv", "420", "444", "mono"])
def test_round_trip(colour: str) -> None:
    data, written = make_stream(17, 11, 3, colour)
    header, frames = y4m.read(io.BytesIO(data))
    got = list(frames)
    assert len(got) == 3 and header.colourspace == colour
    for a, b in zip(got, written, strict=True):
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    if colour.startswith("420"):
        assert header.planes == [(11, 17), (6, 9), (6, 9)]


@pytest.mark.parametrize(
    "data, message",
    [
        (b"", "empty input"),
        (b"RIFF....\n", "missing YUV4MPEG2"),
        (b"YUV4MPEG2 W10\n", "valid H"),
        (b"YUV4MPEG2 W99999 H10\n", "outside"),
        (b"YUV4MPEG2 W10 H10 C422\n", "not supported"),
        (b"YUV4MPEG2 W10 H10 Iz\n", "interlacing"),
        (b"YUV4MPEG2 W10 H10 F30\n", "not N:D"),
        (b"YUV4MPEG2 W10 H10 W12\n", "repeated"),
        (b"YUV4MPEG2 W4 H2 Cmono\nFRAME\n\x00\x01", "truncated"),
        (b"YUV4MPEG2 W4 H2 Cmono\nFRAMX\n" + bytes(8), "does not start with FRAME"),
        (b"YUV4MPEG2 W4 H2" + b" X" * 5000, "header line"),
    ],
)
def test_malformed_streams(data: bytes, message: str) -> None:
    with pytest.raises(y4m.Y4MError, match=message):
        header, frames = y4m.read(io.BytesIO(data))
        list(frames)


def telemed(*args: str) -> subprocess.CompletedProcess[str]:
    return run_telemed("vision", *args)


def test_deinterlace_command(tmp_path: Path) -> None:
    data, written = make_stream(16, 12, 3, flag="b")
    src, dst = tmp_path / "in.y4m", tmp_path / "out.y4m"
    src.write_bytes(data)
    proc = telemed("deinterlace", str(src), str(dst), "--method", "seed-sinc8")
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert report == {
        "frames_in": 3,
        "frames_out": 6,
        "method": "seed-sinc8",
        "field_order": "bff",
    }  # from the I flag
    with dst.open("rb") as f:
        header, frames = y4m.read(f)
        out = list(frames)
    assert header.rate == (60000, 1001) and header.interlacing == "p" and len(out) == 6
    # bff: the bottom field's frame first; every plane de-interlaced with the same method.
    for k, planes in enumerate(written):
        for i, plane in enumerate(planes):
            assert np.array_equal(out[2 * k][i], interpolate_field(plane, 1, "seed-sinc8"))
            assert np.array_equal(out[2 * k + 1][i], interpolate_field(plane, 0, "seed-sinc8"))
    forced = telemed("deinterlace", str(src), str(dst), "--field-order", "tff")
    assert json.loads(forced.stdout)["field_order"] == "tff"


def test_deinterlace_errors_leave_no_output(tmp_path: Path) -> None:
    data, _ = make_stream(16, 12, 2)
    src, dst = tmp_path / "in.y4m", tmp_path / "out.y4m"
    src.write_bytes(data[:-10])  # last frame truncated
    proc = telemed("deinterlace", str(src), str(dst))
    assert proc.returncode == 1 and "frame 1 is truncated" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert not dst.exists() and not (tmp_path / "out.y4m.part").exists()
    for args, message in (
        (["--method", "magic"], "unknown method"),
        (["--field-order", "xyz"], "tff or bff"),
    ):
        bad = telemed("deinterlace", str(src), str(dst), *args)
        assert bad.returncode == 1 and message in bad.stderr
    missing = telemed("deinterlace", str(tmp_path / "nope.y4m"), str(dst))
    assert missing.returncode == 1 and "no such file" in missing.stderr


@given(st.binary(max_size=600))
@settings(max_examples=400, deadline=None)
def test_fuzz_random_bytes_only_raise_y4m_errors(data: bytes) -> None:
    try:
        _, frames = y4m.read(io.BytesIO(data))
        for _ in frames:
            pass
    except y4m.Y4MError:
        pass


@given(st.integers(0, 200), st.binary(max_size=8))
@settings(max_examples=300, deadline=None)
def test_fuzz_corrupted_valid_streams(cut: int, junk: bytes) -> None:
    """A valid stream truncated or with bytes spliced in: decoded frames or a Y4MError."""
    data, _ = make_stream(6, 4, 2, "420")
    mutated = data[:cut] + junk + data[cut + len(junk) :]
    try:
        header, frames = y4m.read(io.BytesIO(mutated))
        for planes in frames:
            assert [p.shape for p in planes] == header.planes
    except y4m.Y4MError:
        pass
