"""``telemed bench server``'s frame-at-time section: a decoded frame at a time, served.

A 720p camera stream of a real clip (``Megamind.avi`` scaled to 1280x720, looped) coded as
the robot codes it (:class:`~shared.codec.composite.CompositeEncoder`: the libx264 layer,
``superfast``, zero latency, a key unit every ``gop`` (60) pictures; the exact ROI, a
centred ellipse of 10 % of the picture, on every 6th picture = 5 per second, and on key
units) is sealed into 32-unit segments in a file server's local volume with its
``media_frame`` rows (SQLite), laid out as the recorder lays them. Then, through the file
server app in this process (``file_server.app.create_app``: authentication, access check,
audit entry, unsealing, the SHA-256 checks, decoding in a worker thread, the answer) over
httpx's ASGI transport, ``GET /visits/{id}/streams/camera-1/frames?at=T`` is timed:

- ``random``: T uniform over the stream (each a new frame; the decoders kept per stream
  rarely help: this is the cold case, decoding from the key unit up to T);
- ``playback``: T stepping one frame at a time (a slider dragged or the video played:
  each request goes on from the decoder the previous one left);

as the decoded planes (``format=y4m``, what ``telemed physician frame`` takes) and as RGB
PNG; then the whole stream's MP4 export (``GET .../export.mp4``, read as it streams):
frames per second of decoding + libx264 encoding on that one core. The same for the
seed's lossy layer (GOP 50, its longest; no B pictures, as a stored stream is decoded in
index order), whose references hold the exact ROI, so every unit
from the key unit is decoded in full. The whole process runs on ONE core
(``sched_setaffinity``: the event loop, the decoding thread, FFmpeg's decoder), after
warm-up; the machine's load average and busy cores are recorded beside the figures (its
cores are shared with other work, which lengthens the wall times), and each request's CPU
time (the process's, all threads) beside its wall time: what the request costs one core.
"""

from __future__ import annotations

import asyncio
import hashlib
import os
import random
import statistics
import tempfile
import time
import uuid
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np

from shared.codec.composite import Codec, CompositeEncoder

W, H = 1280, 720
FPS = 30
SEGMENT_UNITS = 32
EXACT_EVERY = 6
T0 = datetime(2027, 3, 1, 9, 0, tzinfo=UTC)
#: A hash no password matches (nobody signs in here: the token is issued directly).
NO_SIGN_IN = "-"  # noqa: S105
#: The must: a decoded frame at a time served within this, p99, on one core.
MUST_P99_MS = 150.0


def pictures(clip: Path | None, count: int) -> list[list[np.ndarray[Any, Any]]]:
    """``count`` 4:2:0 720p pictures of ``clip`` (looped), or a moving pattern without it."""
    import cv2

    out: list[list[np.ndarray[Any, Any]]] = []
    if clip is not None and clip.exists():
        import av

        with av.open(str(clip)) as container:
            for frame in container.decode(video=0):
                src = np.asarray(frame.to_ndarray(format="rgb24"), np.uint8)
                rgb = cv2.resize(src, (W, H), interpolation=cv2.INTER_AREA)
                yuv = cv2.cvtColor(rgb, cv2.COLOR_RGB2YUV_I420)
                n = (H // 2) * (W // 2)
                rest = yuv[H:].ravel()
                out.append([yuv[:H].copy(), rest[:n].reshape(H // 2, W // 2).copy(),
                            rest[n:].reshape(H // 2, W // 2).copy()])  # fmt: skip
                if len(out) >= count:
                    break
    if not out:
        yy, xx = np.mgrid[0:H, 0:W]
        for k in range(min(count, 64)):
            y = ((xx + 2 * yy + 7 * k) % 256).astype(np.uint8)
            out.append([y, np.full((H // 2, W // 2), 120, np.uint8),
                        np.full((H // 2, W // 2), 130, np.uint8)])  # fmt: skip
    while len(out) < count:
        out.extend(out[: count - len(out)])
    return out[:count]


def roi() -> np.ndarray[Any, Any]:
    """A centred ellipse of 10 % of the picture."""
    yy, xx = np.mgrid[0:H, 0:W]
    a = np.sqrt(0.10 * W * H / np.pi * (W / H))
    b = 0.10 * W * H / (np.pi * a)
    return np.asarray(((xx - W / 2) / a) ** 2 + ((yy - H / 2) / b) ** 2 <= 1.0)


def encode(
    codec: Codec, frames: list[list[np.ndarray[Any, Any]]], gop: int
) -> tuple[list[bytes], list[bool], float]:
    """The units (in index order), their key flags and the encoding's seconds."""
    mask = roi()
    enc = CompositeEncoder(W, H, codec=codec, qp=27, gop=gop, fps=FPS, preset="superfast",
                           bframes=0)  # fmt: skip
    units, keys = [], []
    started = time.perf_counter()
    for k, planes in enumerate(frames):
        for u in enc.encode(planes, mask if k % EXACT_EVERY == 0 else None):
            units.append(u.data)
            keys.append(u.key)
    for u in enc.flush():
        units.append(u.data)
        keys.append(u.key)
    return units, keys, time.perf_counter() - started


async def _hospital(root: Path) -> Any:
    """A workdir with a migrated SQLite database, keys, a physician, a patient and a visit."""
    from shared.db import Encounter, EncounterStatus, Patient, Robot, Role, User
    from shared.db.engine import make_engine, make_sessionmaker
    from shared.db.migrate import upgrade
    from shared.security.keys import Keyring

    url = f"sqlite+aiosqlite:///{root / 'telemed.db'}"
    await upgrade(url)
    keys = Keyring.load(root / "keys", create=True)
    engine = make_engine(url)
    ids = {k: uuid.uuid4() for k in ("doc", "nurse", "robot", "patient", "visit")}
    async with make_sessionmaker(engine)() as db:
        db.add(User(id=ids["doc"], username="dr.bench", display_name="Dr Bench",
                    role=Role.physician, password_hash=NO_SIGN_IN))  # fmt: skip
        db.add(User(id=ids["nurse"], username="nurse.bench", display_name="Nurse",
                    role=Role.nurse, password_hash=NO_SIGN_IN))  # fmt: skip
        db.add(Robot(id=ids["robot"], serial_number="RB-BENCH", display_name="r",
                     secret_hash=NO_SIGN_IN, device_key_sealed=b"-"))  # fmt: skip
        db.add(Patient(id=ids["patient"], identifier="MRN-BENCH", family_name="Doe",
                       given_name="Jane"))  # fmt: skip
        await db.flush()
        db.add(Encounter(id=ids["visit"], robot_id=ids["robot"], patient_id=ids["patient"],
                         practitioner_id=ids["doc"], nurse_id=ids["nurse"],
                         status=EncounterStatus.completed, period_start=T0))  # fmt: skip
        await db.commit()
    await engine.dispose()
    return url, keys, ids


async def _store(ctx: Any, visit: uuid.UUID, units: list[bytes], keys: list[bool]) -> None:
    """Seal the units into 32-unit segments with their index rows, as the recorder does."""
    from file_server.storage.sealing import seal_object
    from shared.db import MediaFrame, MediaKind, MediaSegment

    async with ctx.sessions() as db:
        for seq, first in enumerate(range(0, len(units), SEGMENT_UNITS), start=1):
            group = list(range(first, min(first + SEGMENT_UNITS, len(units))))
            seg_id = uuid.uuid4()
            plaintext = b"".join(units[i] for i in group)
            key = f"visits/{visit}/camera-1/{seq:08d}-{seg_id.hex}.tso"
            await ctx.store.put(key, seal_object(ctx.keys.kek, str(seg_id), str(visit), plaintext))
            db.add(MediaSegment(
                id=seg_id, encounter_id=visit, kind=MediaKind.video, stream="camera-1",
                sequence=seq, codec="composite", container="tso",
                starts_at=T0 + timedelta(seconds=group[0] / FPS),
                ends_at=T0 + timedelta(seconds=group[-1] / FPS), storage_key=key,
                size_bytes=len(plaintext), sha256=hashlib.sha256(plaintext).hexdigest(),
            ))  # fmt: skip
            await db.flush()
            offset = 0
            for i in group:
                db.add(MediaFrame(
                    segment_id=seg_id, encounter_id=visit, stream="camera-1", frame_index=i,
                    captured_at=T0 + timedelta(seconds=i / FPS),
                    sha256=hashlib.sha256(units[i]).hexdigest(), live=True,
                    rtp_timestamp=i * 3000, byte_offset=offset, size_bytes=len(units[i]),
                    is_keyframe=keys[i],
                ))  # fmt: skip
                offset += len(units[i])
        await db.commit()


def _stats(ms: list[float]) -> dict[str, Any]:
    ordered = sorted(ms)

    def q(p: float) -> float:
        return round(ordered[min(len(ordered) - 1, int(round(p * (len(ordered) - 1))))], 1)

    return {"n": len(ms), "p50_ms": round(statistics.median(ms), 1), "p90_ms": q(0.90),
            "p99_ms": q(0.99), "max_ms": round(max(ms), 1),
            "mean_ms": round(statistics.fmean(ms), 1)}  # fmt: skip


async def _serve(
    units: list[bytes], keys: list[bool], requests: int, playback: int, seed: int
) -> dict[str, Any]:
    import httpx

    from file_server.app import create_app
    from file_server.config import FileServerSettings
    from shared.security.tokens import issue_access_token

    with tempfile.TemporaryDirectory(prefix="telemed-bench-frame-at-") as tmp:
        root = Path(tmp)
        url, keyring, ids = await _hospital(root)
        settings = FileServerSettings(
            workdir=root, database_url=url, tls=False, storage_url=str(root / "storage"),
            admin_url="http://x",
        )  # fmt: skip
        app = create_app(settings, keyring)
        token = issue_access_token(keyring.signing_key, subject_kind="user", subject_id=ids["doc"],
                                   role="physician", ttl=timedelta(hours=2))  # fmt: skip
        headers = {"Authorization": f"Bearer {token}"}
        async with app.router.lifespan_context(app):
            await _store(app.state.ctx, ids["visit"], units, keys)
            transport = httpx.ASGITransport(app=app, client=("127.0.0.1", 50001))
            base = f"/visits/{ids['visit']}/streams/camera-1/frames"
            async with httpx.AsyncClient(transport=transport, base_url="http://files") as http:

                async def one(t: float, fmt: str) -> tuple[float, int, float]:
                    at = (T0 + timedelta(seconds=t)).isoformat()
                    started, cpu = time.perf_counter(), time.process_time()
                    r = await http.get(base, params={"at": at, "format": fmt}, headers=headers)
                    took = (time.perf_counter() - started) * 1000
                    cpu_ms = (time.process_time() - cpu) * 1000
                    if r.status_code != 200:
                        raise RuntimeError(f"frame at {at}: {r.status_code} {r.text[:200]}")
                    after = int(r.headers["x-frame-index"]) - int(r.headers["x-key-index"])
                    return took, after, cpu_ms

                duration = (len(units) - 1) / FPS
                rng = random.Random(seed)
                for t in (0.0, duration / 2, duration):  # warm-up (imports, first decoders)
                    await one(t, "y4m")
                    await one(t, "png")
                out: dict[str, Any] = {}
                for fmt in ("y4m", "png"):
                    got = [await one(rng.uniform(0, duration), fmt) for _ in range(requests)]
                    after_key = round(statistics.fmean(g[1] for g in got), 1)
                    out[f"random_{fmt}"] = {**_stats([g[0] for g in got]),
                                            "units_after_key_mean": after_key,
                                            "cpu": _stats([g[2] for g in got])}  # fmt: skip
                start = rng.uniform(0, max(0.0, duration - playback / FPS))
                got = [await one(start + k / FPS + 0.001, "y4m") for k in range(playback)]
                out["playback_y4m"] = {**_stats([g[0] for g in got]),
                                       "cpu": _stats([g[2] for g in got])}  # fmt: skip
                # the MP4 export of the whole stream, streamed through the same app
                started = time.perf_counter()
                size = 0
                async with http.stream("GET", f"/visits/{ids['visit']}/streams/camera-1/"
                                       "export.mp4", headers=headers) as r:  # fmt: skip
                    if r.status_code != 200:
                        raise RuntimeError(f"export: {r.status_code}")
                    async for chunk in r.aiter_bytes():
                        size += len(chunk)
                took = time.perf_counter() - started
                out["export_mp4"] = {"frames": len(units), "seconds": round(took, 2),
                                     "fps": round(len(units) / took, 1), "bytes": size}  # fmt: skip
                decoders = getattr(app.state, "decoders", None)
                if decoders is not None:
                    out["decoder_cache"] = {"hits": decoders.hits, "misses": decoders.misses}
    return out


def run(
    clip: Path | None,
    *,
    x264_frames: int = 600,
    seed_frames: int = 100,
    x264_gop: int = 60,
    seed_gop: int = 50,
    requests: int = 200,
    seed_requests: int = 12,
    playback: int = 90,
    core: int | None = None,
) -> dict[str, Any]:
    """The frame-at-time figures of both lossy layers, on one core; a dict for the report."""
    cpus = sorted(os.sched_getaffinity(0))
    chosen = cpus[-1] if core is None else core
    os.sched_setaffinity(0, {chosen})
    try:
        load_before = os.getloadavg()
        busy_before = _cpu_ticks()
        frames = pictures(clip, max(x264_frames, seed_frames))
        report: dict[str, Any] = {
            "size": f"{W}x{H}", "fps": FPS, "roi_share": 0.10, "exact_every": EXACT_EVERY,
            "segment_units": SEGMENT_UNITS, "core": chosen,
            "clip": clip.name if clip is not None and clip.exists() else "pattern",
            "must_p99_ms": MUST_P99_MS,
        }  # fmt: skip
        plan: list[tuple[Codec, int, int, int]] = [
            ("x264", x264_frames, x264_gop, requests),
            ("seed", seed_frames, seed_gop, seed_requests),
        ]
        for name, n, gop, reqs in plan:
            units, keys, enc_s = encode(name, frames[:n], gop)
            served = asyncio.run(_serve(units, keys, reqs, min(playback, n - 1), seed=15))
            report[name] = {"frames": n, "gop": gop, "key_units": sum(keys),
                            "unit_bytes_mean": round(statistics.fmean(map(len, units))),
                            "encode_s": round(enc_s, 1), **served}  # fmt: skip
        report["must_met"] = report["x264"]["random_y4m"]["p99_ms"] <= MUST_P99_MS and (
            report["x264"]["random_png"]["p99_ms"] <= MUST_P99_MS
        )
        report["load_average"] = {"before": [round(x, 2) for x in load_before],
                                  "after": [round(x, 2) for x in os.getloadavg()]}  # fmt: skip
        report["machine_busy_cores"] = round(_busy_cores(busy_before), 2)
        return report
    finally:
        os.sched_setaffinity(0, set(cpus))


def _cpu_ticks() -> tuple[float, float]:
    """(busy, total) jiffies of the whole machine (``/proc/stat``)."""
    fields = [float(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)
    return sum(fields) - idle, sum(fields)


def _busy_cores(before: tuple[float, float]) -> float:
    """Cores the whole machine kept busy on average since ``before``."""
    busy, total = _cpu_ticks()
    share = (busy - before[0]) / max(1.0, total - before[1])
    return share * (os.cpu_count() or 1)


def print_table(fa: dict[str, Any]) -> None:
    """The section's table."""
    print(f"\nframe at a time, {fa['size']} stored, served on one core (core {fa['core']}); "
          f"load average before {fa['load_average']['before']}, after "
          f"{fa['load_average']['after']}, the machine's cores busy {fa['machine_busy_cores']} "
          f"of {os.cpu_count()} (this run included)")  # fmt: skip
    print(f"{'layer':6} {'GOP':>4} {'request':14} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} "
          f"{'CPU p50':>8} {'CPU p99':>8}")  # fmt: skip
    for layer in ("x264", "seed"):
        r = fa[layer]
        for kind in ("random_y4m", "random_png", "playback_y4m"):
            s = r[kind]
            print(f"{layer:6} {r['gop']:>4} {kind:14} {s['p50_ms']:>8} {s['p99_ms']:>8} "
                  f"{s['max_ms']:>8} {s['cpu']['p50_ms']:>8} {s['cpu']['p99_ms']:>8}")  # fmt: skip
    for layer in ("x264", "seed"):
        e = fa[layer].get("export_mp4")
        if e:
            print(f"{layer:6} MP4 export: {e['frames']} frames in {e['seconds']} s = {e['fps']} "
                  f"fps, {e['bytes']} bytes")  # fmt: skip
    verdict = "met" if fa["must_met"] else "NOT met"
    print(f"must (x264 p99 <= {fa['must_p99_ms']:.0f} ms): {verdict}")


def main() -> None:
    """``python -m benchmarks.frame_at [OUT.json]``: this section alone."""
    import json
    import sys

    clip = (
        Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "video" / "Megamind.avi"
    )
    from benchmarks.machine import machine

    block = machine()
    fa = run(clip)
    print_table(fa)
    out = Path(sys.argv[1]) if len(sys.argv) > 1 else (
        Path(__file__).resolve().parent / "results" / "frame_at.json")  # fmt: skip
    out.write_text(json.dumps({"machine": block, "benchmark": "server.frame_at",
                               "date": datetime.now(UTC).isoformat(timespec="seconds"),
                               "frame_at": fa}, indent=1) + "\n")  # fmt: skip
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
