"""The default de-interlacer (``motion-adaptive``): exact against a per-pixel reference,
perfect on still scenes, streaming bookkeeping, colour, and the CLI on any video file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from shared.vision import y4m
from shared.vision.adaptive import LANCZOS4_TAPS
from shared.vision.deinterlace import (
    DeinterlaceError,
    Deinterlacer,
    FramePool,
    deinterlace,
    interlace,
)
from tests.conftest import run_telemed
from tests.shared.vision.test_deinterlace import mirror


def reference_field(fields: list[np.ndarray], parity: int) -> np.ndarray:
    """Missing rows of fields[2], pixel by pixel, as the module docstring describes."""
    pm2, pm1, cur, np1, np2 = (f.astype(np.int64) for f in fields)
    n, count, w = cur.shape[0], pm1.shape[0], cur.shape[1]
    out = np.zeros((count, w), np.int64)
    lz = [int(t) for t in LANCZOS4_TAPS]
    for m in range(count):
        row = [mirror(m - parity + k, n) for k in range(-3, 5)]
        opp = [mirror(m + k, count) for k in range(-2, 3)]
        for x in range(w):
            c, e = cur[row[3], x], cur[row[4], x]
            p, q = pm1[opp[2], x], np1[opp[2], x]
            d = (p + q) >> 1
            td0 = abs(p - q)
            td1 = (abs(pm2[row[3], x] - c) + abs(pm2[row[4], x] - e)) >> 1
            td2 = (abs(np2[row[3], x] - c) + abs(np2[row[4], x] - e)) >> 1
            diff = max(td0 >> 1, td1, td2)
            if diff == 0:
                out[m, x] = d
                continue
            up, down = pm1[opp[1], x] + np1[opp[1], x], pm1[opp[3], x] + np1[opp[3], x]
            b, f = (up >> 1) - c, (down >> 1) - e
            diff = max(diff, min(d - e, d - c, max(b, f)), -max(d - e, d - c, min(b, f)))
            if abs(c - e) > td0:
                far = pm1[opp[0], x] + np1[opp[0], x] + pm1[opp[4], x] + np1[opp[4], x]
                high = (5570 * (p + q) - 3801 * (up + down) + 1016 * far) >> 2
                value = (high + 4309 * (c + e) - 213 * (cur[row[2], x] + cur[row[5], x])) >> 13
            else:
                value = (sum(t * cur[r, x] for t, r in zip(lz, row, strict=True)) + 4096) >> 13
            out[m, x] = min(max(min(max(value, d - diff), d + diff), 0), 255)
    return out.astype(np.uint8)


def moving_scene(frames: int, h: int, w: int, seed: int) -> list[np.ndarray]:
    """Progressive frames: a textured background with a bright block sliding over it."""
    rng = np.random.default_rng(seed)
    base = rng.integers(40, 200, (h, w)).astype(np.uint8)
    out = []
    for t in range(frames):
        f = base.copy()
        f[2 : h // 2, t : t + 4] = 250
        f[h // 2 :] = np.roll(base[h // 2 :], t, axis=1)  # a panning lower half
        out.append(f)
    return out


@pytest.mark.parametrize("order", ["tff", "bff"])
@pytest.mark.parametrize("shape", [(14, 11), (13, 9)])
def test_matches_the_reference_pixel_by_pixel(order: str, shape: tuple[int, int]) -> None:
    check_against_reference(moving_scene(8, *shape, seed=shape[0]), order)


@pytest.mark.parametrize("kind", ["noise", "extremes"])
def test_matches_the_reference_on_full_range_input(kind: str) -> None:
    """Independent full-range noise, and frames of only 0 and 255: the largest differences,
    edges and bwdif high bands the kernel's arithmetic can meet (it runs in float32)."""
    rng = np.random.default_rng(7)
    if kind == "noise":
        truth = [rng.integers(0, 256, (18, 23), np.uint8) for _ in range(8)]
    else:
        truth = [(rng.integers(0, 2, (18, 23)) * 255).astype(np.uint8) for _ in range(8)]
    for order in ("tff", "bff"):
        check_against_reference(truth, order)


def check_against_reference(truth: list[np.ndarray], order: str) -> None:
    inter = list(interlace(truth, order))  # type: ignore[arg-type]
    got = list(deinterlace(inter, "motion-adaptive", order))  # type: ignore[arg-type]
    assert len(got) == 2 * len(inter) == len(truth) // 2 * 2
    first = 0 if order == "tff" else 1
    fields = [(f[p::2], p) for f in inter for p in (first, 1 - first)]
    last = len(fields) - 1
    for j, out in enumerate(got):
        around = []
        for k in (-2, -1, 0, 1, 2):
            i = j + k + (2 if j + k < 0 else 0) - (2 if j + k > last else 0)
            around.append(fields[i][0])
        parity = fields[j][1]
        assert np.array_equal(out[parity::2], fields[j][0])  # kept rows untouched
        assert np.array_equal(out[1 - parity :: 2], reference_field(around, parity)), j


def test_still_scene_is_restored_exactly() -> None:
    still = np.random.default_rng(5).integers(0, 256, (24, 17), np.uint8)
    got = list(deinterlace(interlace([still] * 6)))
    assert len(got) == 6 and all(np.array_equal(g, still) for g in got)


def test_beats_intra_interpolation_on_motion_and_detail() -> None:
    truth = moving_scene(12, 40, 48, seed=1)
    truth = truth[: len(truth) // 2 * 2]
    inter = list(interlace(truth))

    def err(method: str) -> float:
        outs = list(deinterlace(inter, method))
        return float(
            np.mean([(o.astype(float) - t) ** 2 for o, t in zip(outs, truth, strict=True)])
        )

    assert err("motion-adaptive") < 0.7 * min(err("seed-int"), err("lanczos4"))


def test_streaming_lags_two_fields_and_colour_is_per_channel() -> None:
    rng = np.random.default_rng(2)
    frames = [rng.integers(0, 256, (10, 6, 3), np.uint8) for _ in range(3)]
    engine = Deinterlacer()
    assert len(engine.push(frames[0])) == 0  # fields 0, 1 held
    assert len(engine.push(frames[1])) == 2  # fields 0, 1 out; 2, 3 held
    assert len(engine.push(frames[2])) == 2
    tail = engine.flush()
    assert len(tail) == 2 and engine.flush() == []
    colour = list(deinterlace(frames))
    for c in range(3):
        gray = list(deinterlace([np.ascontiguousarray(f[..., c]) for f in frames]))
        assert all(np.array_equal(a[..., c], b) for a, b in zip(colour, gray, strict=True))
    with pytest.raises(DeinterlaceError, match="differs"):
        engine.push(np.zeros((12, 6, 3), np.uint8))
    with pytest.raises(DeinterlaceError, match="unknown method"):
        Deinterlacer("magic")


@pytest.mark.parametrize("shape", [(1080, 1920), (9, 7)])
def test_output_frames_are_independent(shape: tuple[int, int]) -> None:
    """Frames come from the pool: no two share memory, each stays valid after the engine
    moves on, and writing one changes no other."""
    rng = np.random.default_rng(5)
    frames = [rng.integers(0, 256, shape, np.uint8) for _ in range(9)]
    outs = list(deinterlace(frames))
    assert len(outs) == 18
    assert all(o.shape == shape and o.flags.c_contiguous for o in outs)
    for i, a in enumerate(outs):
        assert not any(np.shares_memory(a, b) for b in outs[i + 1 :])
    copies = [o.copy() for o in outs]
    again = list(deinterlace(frames))  # a second engine: the held frames are not reused
    assert all(np.array_equal(a, b) for a, b in zip(outs, again, strict=True))
    outs[3][...] = 7
    assert all(
        np.array_equal(o, c) for k, (o, c) in enumerate(zip(outs, copies, strict=True)) if k != 3
    )
    kept = outs[-1]
    del outs, again
    assert np.array_equal(kept, copies[-1])


def test_cli_default_method_reads_any_video(tmp_path: Path) -> None:
    """An FFV1 (lossless) Matroska file in, y4m out, matching the library bit for bit."""
    import av

    truth = moving_scene(6, 16, 24, seed=3)
    src = tmp_path / "clip.mkv"
    with av.open(str(src), "w") as container:
        stream = container.add_stream("ffv1", rate=25)
        stream.width, stream.height, stream.pix_fmt = 24, 16, "yuv420p"
        for f in truth:
            yuv = np.concatenate([f, np.full((8, 24), 128, np.uint8)])  # Y, then U and V
            frame = av.VideoFrame.from_ndarray(yuv, format="yuv420p")
            container.mux(stream.encode(frame))
        container.mux(stream.encode(None))
    dst = tmp_path / "out.y4m"
    proc = run_telemed("vision", "deinterlace", str(src), str(dst))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    assert summary == {
        "frames_in": 6,
        "frames_out": 12,
        "method": "motion-adaptive",
        "field_order": "tff",
    }
    with dst.open("rb") as f:
        header, frames = y4m.read(f)
        luma = [planes[0] for planes in frames]
    assert header.rate == (50, 1) and len(luma) == 12
    expected = list(deinterlace(truth))
    assert all(np.array_equal(a, b) for a, b in zip(luma, expected, strict=True))
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"not a video at all" * 10)
    bad = run_telemed("vision", "deinterlace", str(junk), str(dst))
    assert bad.returncode == 1 and "cannot open" in bad.stderr
    assert len(bad.stderr.strip().splitlines()) == 1


def test_pool_reuses_only_frames_no_one_holds() -> None:
    """A frame (or a view of it) that anyone still holds is never handed out again; one
    let go is; the pool keeps no more than its budget."""
    pool = FramePool(max_bytes=3 * 100)
    a = pool.take((10, 10))
    b = pool.take((10, 10))
    view = b[2:4]
    a_id = id(a)
    del a, b
    c = pool.take((10, 10))
    assert id(c) == a_id  # a was let go
    d = pool.take((10, 10))
    assert not np.shares_memory(d, view)  # b lives on in its view
    e = pool.take((10, 10))  # the third frame of the budget
    g = pool.take((10, 10))  # beyond it: a plain array the pool does not keep
    assert len(pool) == 3
    assert len({id(x) for x in (c, d, e, g)}) == 4
    other = pool.take((5, 20))  # another shape: never a frame of the wrong shape
    assert other.shape == (5, 20) and len(pool) == 3
    del c
    assert pool.take((10, 10)).shape == (10, 10)


def test_pool_makes_room_for_a_new_shape() -> None:
    """Unheld frames of a shape no longer asked for are let go, oldest first, so the pool
    does not stay full of them; held ones are kept."""
    pool = FramePool(max_bytes=4 * 100)
    small = [pool.take((10, 10)) for _ in range(4)]
    kept = small[1]
    del small
    big = [pool.take((20, 10)) for _ in range(2)]  # 200 bytes each: room made for the first
    assert len(pool) == 2  # the held small frame and one big one (no room for the second)
    again = pool.take((10, 10))
    assert again is not kept
    del big, again
    assert id(pool.take((20, 10))) in {id(f) for f in pool._frames}


def test_pool_under_threads_never_hands_one_frame_twice() -> None:
    """Engines on several threads: every frame a thread holds is its own."""
    from concurrent.futures import ThreadPoolExecutor

    pool = FramePool(max_bytes=64 * 16)

    def work(seed: int) -> bool:
        held = []
        for k in range(200):
            frame = pool.take((4, 4))
            frame[...] = seed
            held.append(frame)
            if k % 3 == 0:
                held.pop(0)
            if any(int(h[0, 0]) != seed for h in held):
                return False
        return True

    with ThreadPoolExecutor(4) as ex:
        assert all(ex.map(work, range(1, 9)))
