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
        (["encode", str(src), "o"], "only --lossless"),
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
