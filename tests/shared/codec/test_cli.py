"""``telemed codec encode --lossless`` / ``decode``: the contract, ROIs, and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np

from tests.conftest import run_telemed

DATA = Path(__file__).parents[2] / "data" / "images"


def test_encode_decode_png_with_polygon_roi(tmp_path: Path) -> None:
    src = tmp_path / "in.png"
    shutil.copy(DATA / "4.1.05.png", src)
    out, back, mask = tmp_path / "x.tml", tmp_path / "back.png", tmp_path / "mask.png"
    enc = run_telemed(
        "codec", "encode", str(src), str(out), "--lossless",
        "--roi-polygon", "20,20;200,40;180,230;30,200",
    )  # fmt: skip
    assert enc.returncode == 0, enc.stderr
    assert json.loads(enc.stdout)["bytes"] == out.stat().st_size
    dec = run_telemed("codec", "decode", str(out), str(back), "--mask-out", str(mask))
    assert dec.returncode == 0, dec.stderr
    original, decoded = cv2.imread(str(src)), cv2.imread(str(back))
    roi = cv2.imread(str(mask), cv2.IMREAD_GRAYSCALE) > 0
    assert json.loads(dec.stdout)["roi_pixels"] == int(roi.sum()) > 0
    assert np.array_equal(decoded[roi], original[roi]) and not decoded[~roi].any()


def test_whole_image_and_mask_file(tmp_path: Path) -> None:
    src = DATA / "camera.png"
    m = np.zeros((256, 256), np.uint8)
    m[50:150, 60:200] = 255
    cv2.imwrite(str(tmp_path / "m.png"), m)
    for extra in ([], ["--roi-mask", str(tmp_path / "m.png")], ["--roi-rect", "60,50,140,100"]):
        out = tmp_path / "c.tml"
        assert (
            run_telemed("codec", "encode", str(src), str(out), "--lossless", *extra).returncode == 0
        )
        back = tmp_path / "c.png"
        assert run_telemed("codec", "decode", str(out), str(back)).returncode == 0
        a, b = cv2.imread(str(src), 0), cv2.imread(str(back), 0)
        sel = m > 0 if extra else np.ones_like(m, bool)
        assert np.array_equal(a[sel], b[sel])


def test_bad_input_is_one_line(tmp_path: Path) -> None:
    src = DATA / "camera.png"
    cases = [
        (["encode", str(tmp_path / "none.png"), "o", "--lossless"], "no such file"),
        (["encode", str(src), "o", "--qp", "60"], "--qp must be within 0..51"),
        (["encode", str(src), "o", "--codec", "vp9"], "--codec must be seed or x264"),
        (["encode", str(src), "o", "--lossless", "--roi-rect", "1,2"], "X,Y,W,H"),
        (["encode", str(src), "o", "--lossless", "--roi-rect", "0,0,999,9"], "not inside"),
        (["encode", str(src), "o", "--lossless", "--predictor", "x"], "gap or med"),
        (["decode", str(src), str(tmp_path / "x.png")], "bad magic"),
        (["decode", str(tmp_path / "none.tml"), str(tmp_path / "x.png")], "no such file"),
    ]
    for args, message in cases:
        proc = run_telemed("codec", *args)
        assert proc.returncode == 1, (args, proc.stdout)
        assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    assert not (tmp_path / "x.png").exists()


def _y4m(path: Path, frames: int, w: int = 96, h: int = 64) -> list:
    from shared.vision import y4m
    from tests.shared.codec.lossy_clips import clip

    pictures = clip(frames, h=h, w=w)
    header = y4m.Y4MHeader(w, h, (25, 1), "p", (1, 1), "420jpeg")
    with path.open("wb") as out:
        y4m.write_header(out, header)
        for p in pictures:
            y4m.write_frame(out, header, p)
    return pictures


def test_video_encode_decode_export(tmp_path: Path) -> None:
    import av

    from shared.vision import y4m

    src = tmp_path / "in.y4m"
    pictures = _y4m(src, 12)
    m = np.zeros((64, 96), np.uint8)
    m[16:48, 20:70] = 255
    cv2.imwrite(str(tmp_path / "m.png"), m)
    for codec in ("seed", "x264"):
        out = tmp_path / f"{codec}.tmv"
        mask = str(tmp_path / "m.png")
        enc = run_telemed(
            "codec", "encode", str(src), str(out), "--roi-mask", mask,
            "--codec", codec, "--qp", "30", "--gop", "10",
        )  # fmt: skip
        assert enc.returncode == 0, enc.stderr
        info = json.loads(enc.stdout)
        assert info["frames"] == 12 and info["bytes"] == out.stat().st_size
        assert info["lossless_bytes"] > 0 and info["lossy_bytes"] > 0
        back = tmp_path / f"{codec}.y4m"
        dec = run_telemed("codec", "decode", str(out), str(back))
        assert dec.returncode == 0, dec.stderr
        assert json.loads(dec.stdout) == {
            "width": 96,
            "height": 64,
            "frames": 12,
            "errors": 0,
            "concealed": 0,
        }
        with back.open("rb") as stream:
            _, frames = y4m.read(stream)
            decoded = list(frames)
        sel = m > 0
        assert all(
            np.array_equal(d[0][sel], p[0][sel]) for d, p in zip(decoded, pictures, strict=True)
        )
        for suffix in (".mp4", ".mkv"):
            movie = tmp_path / f"{codec}{suffix}"
            exp = run_telemed("codec", "export", str(out), str(movie))
            assert exp.returncode == 0, exp.stderr
            with av.open(str(movie)) as c:
                assert c.streams.video[0].codec_context.name == "h264"
                assert sum(1 for _ in c.decode(video=0)) == 12
    # a damaged unit in the file: counted, concealed, the rest decodes
    data = bytearray((tmp_path / "seed.tmv").read_bytes())
    data[len(data) // 2] ^= 0xFF
    (tmp_path / "bad.tmv").write_bytes(bytes(data))
    dec = run_telemed("codec", "decode", str(tmp_path / "bad.tmv"), str(tmp_path / "bad.y4m"))
    assert dec.returncode == 0, dec.stderr
    report = json.loads(dec.stdout)
    assert report["frames"] == 12 and report["errors"] >= 1 and report["concealed"] >= 1


def test_lossy_image_and_video_errors(tmp_path: Path) -> None:
    src = DATA / "camera.png"
    out, back = tmp_path / "c.tmi", tmp_path / "c.png"
    m = np.zeros((256, 256), np.uint8)
    m[50:150, 60:200] = 255
    cv2.imwrite(str(tmp_path / "m.png"), m)
    enc = run_telemed(
        "codec", "encode", str(src), str(out), "--qp", "32", "--roi-mask", str(tmp_path / "m.png")
    )
    assert enc.returncode == 0, enc.stderr
    assert run_telemed("codec", "decode", str(out), str(back)).returncode == 0
    a, b = cv2.imread(str(src), 0), cv2.imread(str(back), 0)
    assert np.array_equal(a[m > 0], b[m > 0]) and not np.array_equal(a, b)
    video = tmp_path / "v.y4m"
    _y4m(video, 2)
    (tmp_path / "odd.y4m").write_bytes(
        b"YUV4MPEG2 W9 H8 F25:1 C420jpeg\n" + b"FRAME\n" + bytes(9 * 8 + 2 * 5 * 4)
    )
    cases = [
        (["encode", str(video), "o.tmv", "--lossless"], "--lossless codes images"),
        (["encode", str(tmp_path / "odd.y4m"), "o.tmv"], "must be even"),
        (["encode", str(video), "o.tmv", "--roi-mask", str(tmp_path / "m.png")], "ROI mask"),
        (["export", str(out), str(tmp_path / "x.avi")], "bad magic"),
        (["decode", str(tmp_path / "none.tmv"), "x.y4m"], "no such file"),
    ]
    for args, message in cases:
        proc = run_telemed("codec", *args)
        assert proc.returncode == 1, (args, proc.stdout)
        assert message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr
    enc = run_telemed("codec", "encode", str(video), str(tmp_path / "v.tmv"))
    assert enc.returncode == 0
    for args, message in [
        (["decode", str(tmp_path / "v.tmv"), str(tmp_path / "v.png")], "decodes to .y4m"),
        (["export", str(tmp_path / "v.tmv"), str(tmp_path / "v.avi")], ".mp4 or .mkv"),
    ]:
        proc = run_telemed("codec", *args)
        assert proc.returncode == 1 and message in proc.stderr, proc.stderr
